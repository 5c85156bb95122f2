"""The simulator's communication model: range, latency and loss decide what each agent knows."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gcs.scenario import Scenario, SimOptions, SwarmSpec
from gcs.sim import PEER_TIMEOUT_S, Knowledge, simulate


def fleet(xs: list[float]) -> np.ndarray:
    return np.array([[x, 0.0, 5.0, 0.0] for x in xs])


def test_range_limits_who_is_heard() -> None:
    knowledge = Knowledge(
        3, comm_range_m=100.0, delay_ticks=0, loss_probability=0.0, rng=np.random.default_rng(0)
    )
    states = fleet([0.0, 80.0, 300.0])
    knowledge.deliver(0.0, states)
    rows, known = knowledge.view(0, 0.0, states)
    assert rows.tolist() == [0, 1]  # itself first, then the one in range
    assert np.array_equal(known, states[[0, 1]])
    assert knowledge.view(2, 0.0, states)[0].tolist() == [2]  # out of everyone's range


def test_latency_delivers_old_states() -> None:
    knowledge = Knowledge(
        2, math.inf, delay_ticks=2, loss_probability=0.0, rng=np.random.default_rng(0)
    )
    history = [fleet([0.0, 50.0 + k]) for k in range(4)]
    for k, states in enumerate(history):
        knowledge.deliver(0.2 * k, states)
    _, known = knowledge.view(0, 0.6, history[-1])
    assert known[1, 0] == pytest.approx(history[1][1, 0])  # two ticks old
    assert known[0, 0] == history[-1][0, 0]  # its own state is always current


def test_lost_messages_age_out() -> None:
    knowledge = Knowledge(
        2, math.inf, delay_ticks=0, loss_probability=1.0, rng=np.random.default_rng(0)
    )
    states = fleet([0.0, 50.0])
    knowledge.deliver(0.0, states)
    assert knowledge.view(0, 0.0, states)[0].tolist() == [0]
    heard = Knowledge(2, math.inf, 0, 0.0, np.random.default_rng(0))
    heard.deliver(0.0, states)
    assert heard.view(0, PEER_TIMEOUT_S, states)[0].tolist() == [0, 1]
    assert heard.view(0, PEER_TIMEOUT_S + 0.01, states)[0].tolist() == [0]


def test_imperfect_links_still_fly_and_change_the_run() -> None:
    base = Scenario(
        name="links",
        duration_s=20.0,
        target=(0.0, 500.0),
        arrival_radius_m=10.0,
        swarm=SwarmSpec(n=4, start=(0.0, 0.0), start_radius_m=40.0),
    )
    lossy = dataclasses.replace(base, sim=SimOptions(latency_s=0.4, loss_probability=0.3))
    perfect_run = simulate(base, 1).summary
    lossy_run = simulate(lossy, 1).summary
    assert lossy_run["collisions_uav"] == 0 and lossy_run["fallback_ticks"] == 0
    assert lossy_run["min_separation_m"] != perfect_run["min_separation_m"]
