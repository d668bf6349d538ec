"""Host-device setup, explicit: :func:`use_host_devices`.

Importing ``gencontrol_jax`` changes nothing about JAX's devices. On a CPU, a process
that wants the swarm sharded over its cores calls ``gc.use_host_devices()`` (every
core) or ``gc.use_host_devices(n)`` before its first JAX computation; the ``gencontrol``
command and the benchmarks do (``GENCONTROL_HOST_DEVICES=n`` sets their count). On CPUs
with AVX-512 it also asks XLA for 512-bit vectors (measured 25 % more simulations per
second in ``benchmarks/throughput.py``). Both only affect the CPU platform; on a GPU
machine the GPUs are used as usual. Results for a seed do not depend on the count (the
swarm is padded with masked particles; tested).
"""

import os

import jax

_COUNT = "--xla_force_host_platform_device_count"
_WIDTH = "--xla_cpu_prefer_vector_width"
ENV = "GENCONTROL_HOST_DEVICES"


def _has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return " avx512f" in f.read(1 << 16)
    except OSError:
        return False


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # a JAX without the probe: assume it has
        return True


def use_host_devices(count: int | None = None) -> int:
    """Expose ``count`` CPU cores (default: ``$GENCONTROL_HOST_DEVICES``, else every core)
    as JAX host devices, over which the tuner shards a swarm. Call it before the first
    JAX computation of the process (JAX fixes its devices then): once JAX has started, a
    different count is refused with a ``RuntimeError`` that says so. Worker processes
    the library starts inherit the count. Returns the number of CPU devices.
    """
    if count is None:
        wanted = os.environ.get(ENV, "").strip()
        try:
            count = int(wanted) if wanted else (os.cpu_count() or 1)
        except ValueError:
            raise ValueError(f"{ENV} must be a whole number of devices, got {wanted!r}") from None
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"use_host_devices: count must be a whole number >= 1, got {count!r}")
    flags = os.environ.get("XLA_FLAGS", "")
    if _COUNT in flags:  # the user's own XLA flag wins
        count = int(flags.split(_COUNT + "=", 1)[1].split()[0])
    if _backend_started():
        have = len(jax.devices("cpu"))
        if have != count:
            raise RuntimeError(
                f"use_host_devices({count}): JAX has already started with {have} CPU "
                "device(s); call gc.use_host_devices() before the process's first JAX "
                "computation (right after the imports)"
            )
        return have
    if _WIDTH not in flags and _has_avx512():
        os.environ["XLA_FLAGS"] = f"{flags} {_WIDTH}=512".strip()
    if _COUNT not in flags:
        jax.config.update("jax_num_cpu_devices", count)
        os.environ["JAX_NUM_CPU_DEVICES"] = str(count)  # for child processes
    return count
