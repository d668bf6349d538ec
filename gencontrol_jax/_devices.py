"""Host-device setup: expose every CPU core as a JAX device before JAX starts.

JAX reads ``XLA_FLAGS`` once, when its backend first initialises. Importing
``gencontrol_jax`` before anything touches a JAX device therefore gives one host
device per core (two on a 2-core CI machine), which the tuner shards the swarm
over; on CPUs with AVX-512 it also asks XLA for 512-bit vectors (measured 25 %
more simulations per second in ``benchmarks/throughput.py``). Both only affect
the CPU platform; on a GPU machine the GPUs are used as usual. Set
``GENCONTROL_HOST_DEVICES=1`` (or your own flags) to opt out.
"""

import os

_COUNT = "--xla_force_host_platform_device_count"
_WIDTH = "--xla_cpu_prefer_vector_width"


def _has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return " avx512f" in f.read(1 << 16)
    except OSError:
        return False


def configure_host_devices() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    extra = []
    if _COUNT not in flags:
        wanted = os.environ.get("GENCONTROL_HOST_DEVICES")
        count = int(wanted) if wanted else (os.cpu_count() or 1)
        if count > 1:
            extra.append(f"{_COUNT}={count}")
    if _WIDTH not in flags and _has_avx512():
        extra.append(f"{_WIDTH}=512")
    if extra:
        os.environ["XLA_FLAGS"] = " ".join([flags, *extra]).strip()
