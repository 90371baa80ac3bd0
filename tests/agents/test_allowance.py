from hypothesis import given, settings
from hypothesis import strategies as st

from vogs_cp.agents.runtime.allowance import SLACK_BYTES, split_budget


def test_first_frame_is_an_equal_split():
    assert split_budget(20_000, ["b", "a"], {}) == {"a": 10_000, "b": 10_000}


def test_a_satisfied_neighbour_gets_its_demand_and_the_rest_goes_to_the_hungry():
    grants = split_budget(20_000, ["a", "b"], {"a": (10_000, 10_000), "b": (688, 10_000)}, margin=1.25)
    assert grants["b"] == int(688 * 1.25) + SLACK_BYTES
    assert grants["a"] == 20_000 - grants["b"]


def test_everyone_satisfied_shares_the_spare():
    grants = split_budget(10_000, ["a", "b"], {"a": (100, 5_000), "b": (200, 5_000)})
    demand_a, demand_b = int(100 * 1.25) + SLACK_BYTES, int(200 * 1.25) + SLACK_BYTES  # 221, 346
    spare_each = (10_000 - demand_a - demand_b) // 2  # 4716: what the demands leave, split equally
    assert grants == {"a": demand_a + spare_each, "b": demand_b + spare_each}


@settings(max_examples=300, deadline=None)
@given(
    budget=st.integers(0, 5_000_000),
    last=st.dictionaries(st.sampled_from("abcdef"), st.tuples(st.integers(0, 3_000_000), st.integers(0, 3_000_000))),
    peers=st.lists(st.sampled_from("abcdef"), min_size=1, unique=True),
)
def test_grants_never_exceed_the_budget_and_cover_every_peer(budget, last, peers):
    grants = split_budget(budget, peers, last)
    assert set(grants) == set(peers)
    assert sum(grants.values()) <= budget
    assert min(grants.values()) >= 0
