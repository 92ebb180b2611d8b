"""The slot pool binds AVs for life and the receiver-side loss model is seeded per link."""

import math

import pytest
from scipy import stats

from av_agent_node.comms import BernoulliLink, CommConfig, CommError, Receiver
from sumo_bridge_node.slots import SlotPool


def test_slots_bind_for_life_and_free_on_exit():
    pool = SlotPool(2)
    pool.update(["a", "b", "c"])
    assert pool.bound == {0: "a", 1: "b"} and pool.unbound == ["c"]
    pool.update(["b", "c", "d"])  # a left: its slot goes to the first waiting AV
    assert pool.bound == {0: "c", 1: "b"} and pool.unbound == ["d"]
    pool.update(["d", "b", "c"])  # order changes never rebind
    assert pool.bound == {0: "c", 1: "b"}
    assert pool.ever_unbound == {"c", "d"}
    assert pool.slot_of("b") == 1 and pool.slot_of("zz") is None
    pool.reset()
    assert pool.bound == {} and pool.ever_unbound == set()


def test_empty_pool_leaves_everyone_to_idm():
    pool = SlotPool(0)
    pool.update(["a"])
    assert pool.bound == {} and pool.unbound == ["a"]
    with pytest.raises(ValueError, match="pool size"):
        SlotPool(-1)


def test_bernoulli_loss_rate_within_binomial_tolerance():
    n, p = 20000, 0.3
    link = BernoulliLink(p, seed=7, receiver="r", sender="s")
    lost = sum(not link.delivered(k) for k in range(n))
    lo, hi = stats.binom.ppf([0.0005, 0.9995], n, p)
    assert lo <= lost <= hi


def test_losses_depend_only_on_seed_link_and_step():
    a = BernoulliLink(0.5, 1, "r", "s")
    b = BernoulliLink(0.5, 1, "r", "s")
    full = [a.delivered(k) for k in range(100)]
    sparse = {k: b.delivered(k) for k in range(3, 100, 7)}  # skipped steps still consume draws
    assert all(full[k] == v for k, v in sparse.items())
    other_link = BernoulliLink(0.5, 1, "s", "r")
    other_seed = BernoulliLink(0.5, 2, "r", "s")
    other_episode = BernoulliLink(0.5, 1, "r", "s", episode=1)
    for other in (other_link, other_seed, other_episode):
        assert [other.delivered(k) for k in range(100)] != full
    with pytest.raises(ValueError, match="after step"):
        a.delivered(5)


@pytest.mark.parametrize("p, expected", [(0.0, True), (1.0, False)])
def test_extreme_loss_rates(p, expected):
    link = BernoulliLink(p, 3, "r", "s")
    assert all(link.delivered(k) is expected for k in range(200))


def test_range_limit_drops_exactly_the_far_links():
    rx = Receiver(CommConfig(loss=0.0, range_m=50.0), "me")
    assert rx.hears("near", 0, 49.9) and rx.hears("edge", 0, -50.0)
    assert not rx.hears("far", 0, 50.1)
    assert (rx.offered_count, rx.heard_count) == (3, 2)


@pytest.mark.parametrize("kwargs, message", [({"loss": 1.5}, "loss"), ({"loss": -0.1}, "loss"),
                                             ({"range_m": math.nan}, "range_m"),
                                             ({"range_m": -1.0}, "range_m"), ({"seed": -3}, "seed")])
def test_bad_comm_settings_are_refused(kwargs, message):
    with pytest.raises(CommError, match=message):
        CommConfig(**kwargs)
