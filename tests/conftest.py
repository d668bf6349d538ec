"""Shared fixtures: import the library first (host devices), fixed keys, the paper case."""

import jax
import pytest

import gencontrol_jax as gc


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
    return gc.nominal_values(*paper)
