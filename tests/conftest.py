"""Fixtures shared by the test modules. Helpers and constants they import live in
`tests.support`; the tests that start processes or sessions are marked `slow`."""

from __future__ import annotations

import pytest

from agent.scenario import Scenario, load_scenario
from tests.support.scenarios import S1_N3


@pytest.fixture(scope="session")
def s1_n3() -> Scenario:
    """The shipped three-vehicle scenario (`tests.support.scenarios.S1_N3`), loaded once."""
    return load_scenario(S1_N3)
