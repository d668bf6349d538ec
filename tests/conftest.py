"""Shared fixtures: every core a JAX device (before any test computes), fixed keys,
the paper case."""

import gencontrol_jax as gc

gc.use_host_devices()

import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def key():
    return jax.random.key(0)


@pytest.fixture(scope="session")
def paper():
    return gc.paper_case()


@pytest.fixture(scope="session")
def paper_rl():
    return gc.paper_case(inductor_resistance=0.1)


@pytest.fixture(scope="session")
def nominal(paper):
    return paper.nominal_values()
