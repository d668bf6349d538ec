"""Host-device setup: expose every CPU core as a JAX device before JAX starts.

JAX reads ``XLA_FLAGS`` once, when its backend first initialises. Importing
``gencontrol_jax`` before anything touches a JAX device therefore gives one host
device per core (two on a 2-core CI machine), which the tuner shards the swarm
over. It only affects the CPU platform; on a GPU machine the GPUs are used as
usual. Set ``GENCONTROL_HOST_DEVICES=1`` (or your own
``--xla_force_host_platform_device_count``) to opt out.
"""

import os

_FLAG = "--xla_force_host_platform_device_count"


def configure_host_devices() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if _FLAG in flags:
        return
    wanted = os.environ.get("GENCONTROL_HOST_DEVICES")
    count = int(wanted) if wanted else (os.cpu_count() or 1)
    if count > 1:
        os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}={count}".strip()
