"""The slot pool binds AVs for life; the receiver-side link models behave as specified."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats

from fleet_control.comms import CommConfig, CommError, Link, Receiver, mean_burst_length_ge
from fleet_control.slots import SlotPool


def test_slots_bind_for_life_and_free_on_exit():
    pool = SlotPool(2)
    pool.update(["a", "b", "c"])
    assert pool.bound == {0: "a", 1: "b"} and pool.unbound == ["c"]
    pool.update(["b", "c", "d"])  # a left: its slot goes to the first waiting AV
    assert pool.bound == {0: "c", 1: "b"} and pool.unbound == ["d"]
    pool.update(["d", "b", "c"])  # order changes never rebind
    assert pool.bound == {0: "c", 1: "b"}
    assert pool.ever_unbound == {"c", "d"}
    pool.reset()
    assert pool.bound == {} and pool.ever_unbound == set()


def test_a_slot_out_of_service_gives_its_av_to_a_free_slot_and_returns():
    pool = SlotPool(3)
    pool.update(["a", "b"])
    assert pool.take_out(0) == "a" and 0 not in pool.bound
    pool.update(["a", "b"])
    assert pool.bound == {1: "b", 2: "a"}  # a rebinds to the free slot, not to the dead one
    assert pool.take_out(2) == "a"
    pool.update(["a", "b", "c"])
    assert pool.bound == {1: "b"} and pool.unbound == ["a", "c"]  # no slot left in service: IDM
    pool.put_back(0)
    pool.update(["a", "b", "c"])
    assert pool.bound == {0: "a", 1: "b"} and pool.unbound == ["c"]
    assert pool.take_out(2) is None  # nothing bound there


def test_empty_pool_leaves_everyone_to_idm():
    pool = SlotPool(0)
    pool.update(["a"])
    assert pool.bound == {} and pool.unbound == ["a"]
    with pytest.raises(ValueError, match="pool size"):
        SlotPool(-1)


def _losses(config, n, receiver="r", sender="s", episode=0):
    link = Link(config, receiver, sender, episode)
    return np.array([not link.delivered(k) for k in range(n)])


def test_bernoulli_loss_rate_within_binomial_tolerance():
    n, p = 20000, 0.3
    lost = _losses(CommConfig(loss=p, seed=7), n).sum()
    lo, hi = stats.binom.ppf([0.0005, 0.9995], n, p)
    assert lo <= lost <= hi


def _bursts(lost):
    runs, run = [], 0
    for x in lost:
        if x:
            run += 1
        elif run:
            runs.append(run)
            run = 0
    return runs


@pytest.mark.parametrize("p_gb, p_bg, lg, lb", [(0.05, 0.25, 0.0, 1.0), (0.1, 0.3, 0.05, 0.8)])
def test_gilbert_elliott_matches_its_mean_loss_and_burst_length(p_gb, p_bg, lg, lb):
    cfg = CommConfig(model="gilbert-elliott", p_gb=p_gb, p_bg=p_bg, loss_good=lg, loss_bad=lb, seed=11)
    lost = _losses(cfg, 200_000)
    # Correlated samples: a loose but meaningful tolerance (several standard errors).
    assert lost.mean() == pytest.approx(cfg.mean_loss, abs=0.01)
    assert np.mean(_bursts(lost)) == pytest.approx(cfg.mean_burst_length, rel=0.05)


def test_simple_gilbert_burst_length_is_one_over_p_bg():
    assert mean_burst_length_ge(0.1, 0.25, 0.0, 1.0) == pytest.approx(4.0)
    assert CommConfig(loss=0.5).mean_burst_length == pytest.approx(2.0)
    assert "mean burst 4.00" in CommConfig(model="gilbert-elliott", p_gb=0.1, p_bg=0.25).describe()


def test_losses_depend_only_on_seed_episode_link_and_step():
    cfg = CommConfig(loss=0.5, seed=1)
    full = _losses(cfg, 100)
    sparse = Link(cfg, "r", "s")
    assert all(full[k] == (not sparse.delivered(k)) for k in range(3, 100, 7))  # skipped steps still draw
    for other in (_losses(cfg, 100, receiver="s", sender="r"), _losses(CommConfig(loss=0.5, seed=2), 100),
                  _losses(cfg, 100, episode=1)):
        assert (other != full).any()
    with pytest.raises(ValueError, match="after step"):
        sparse.delivered(5)


def test_comm_seed_and_traffic_seed_are_independent():
    # The loss streams depend on the comm seed only; the traffic's RNG is never touched.
    np.random.seed(123)
    before = np.random.random(3)
    np.random.seed(123)
    _losses(CommConfig(loss=0.5, seed=9), 50)
    assert (np.random.random(3) == before).all()
    assert (_losses(CommConfig(loss=0.5, seed=9), 50) == _losses(CommConfig(loss=0.5, seed=9), 50)).all()


@pytest.mark.parametrize("p, delivered", [(0.0, True), (1.0, False)])
def test_extreme_loss_rates(p, delivered):
    link = Link(CommConfig(loss=p), "r", "s")
    assert all(link.delivered(k) is delivered for k in range(200))


def test_range_limit_drops_exactly_the_far_links():
    rx = Receiver(CommConfig(range_m=50.0), "me")
    for who, d in (("near", 49.9), ("edge", -50.0), ("far", 50.1)):
        rx.offer(who, 0, who, d)
    assert set(rx.heard(0)) == {"near", "edge"}
    assert rx.stats["far"].offered == 1 and rx.stats["far"].delivered == 0
    assert rx.totals().ratio == pytest.approx(2 / 3)


def test_delay_delivers_exactly_k_steps_late():
    rx = Receiver(CommConfig(delay=3), "me")
    seen = {}
    for step in range(10):
        rx.offer("n", step, f"sent@{step}", 0.0)
        seen[step] = rx.heard(step).get("n")
    assert [seen[s] for s in range(3)] == [None, None, None]
    assert all(seen[s] == f"sent@{s - 3}" for s in range(3, 10))


def test_mask_vs_reuse_between_receptions():
    for stale, expect in (("mask", [0, None, None, None, 4]), ("reuse", [0, 0, 0, None, 4])):
        rx = Receiver(CommConfig(max_age=2, stale=stale), "me")
        got = []
        for step in range(5):
            if step in (0, 4):  # only these two messages are sent
                rx.offer("n", step, step, 0.0)
            got.append(rx.heard(step).get("n"))
        assert got == expect, stale


@pytest.mark.parametrize("kwargs, message", [
    ({"loss": 1.5}, "loss"), ({"loss": -0.1}, "loss"), ({"model": "carrier-pigeon"}, "model"),
    ({"model": "gilbert-elliott", "p_gb": 0.0, "p_bg": 0.0}, "both be 0"),
    ({"range_m": math.nan}, "range_m"), ({"range_m": -1.0}, "range_m"), ({"seed": -3}, "seed"),
    ({"delay": -1}, "delay"), ({"delay": 2, "max_age": 1}, "max_age"), ({"stale": "guess"}, "stale"),
])
def test_bad_comm_settings_are_refused(kwargs, message):
    with pytest.raises(CommError, match=message):
        CommConfig(**kwargs)


@given(st.sets(st.integers(0, 499), min_size=1))
def test_a_listener_name_gives_back_its_slots(slots):
    from fleet_contract import topics

    name = topics.listener(slots)
    assert topics.listener_slots(name) == slots
    assert name.startswith("_av_controller_") and name.endswith("_listen")


def test_listener_names_by_hand():
    from fleet_contract import topics

    assert topics.listener([3]) == "_av_controller_3_listen"
    assert topics.listener([5, 0, 1, 2]) == "_av_controller_0to2_5_listen"
    for other in ("av_controller_3", "_av_controller_3_listen_x", "_av_controller__listen", "_av_controller_2to_listen"):
        assert topics.listener_slots(other) is None
