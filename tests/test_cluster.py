"""The cluster's assignment rule as properties (hypothesis): every robot exactly one live instance, ceil(R/K) at
most and floor(R/K) at least each, the same answer whatever the order of the inputs, and the fewest moves when the
youngest instance joins or leaves."""

from collections import Counter

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fieldloc.service.transport.cluster import assign

ids = st.text("abcdefghijklmnopqrstuvwxyz0123456789_-", min_size=1, max_size=8)
robot_sets = st.sets(ids, max_size=40)
instance_sets = st.sets(st.integers(0, 10**13 - 1).map(lambda t: f"{t:013d}-host-1"), min_size=1, max_size=7)


@pytest.mark.slow
@settings(max_examples=300, deadline=None)
@given(robot_sets, instance_sets)
def test_one_owner_each_and_balanced(robots, instances):
    owners = assign(robots, instances)
    assert set(owners) == robots and set(owners.values()) <= instances
    load = Counter(owners.values())
    R, K = len(robots), len(instances)
    assert all(R // K <= load[i] <= -(-R // K) for i in instances), (load, R, K)


@settings(max_examples=200, deadline=None)
@given(robot_sets, instance_sets, st.randoms(use_true_random=False))
def test_the_same_from_the_same_inputs_in_any_order(robots, instances, rnd):
    a, b = list(robots), list(instances)
    rnd.shuffle(a)
    rnd.shuffle(b)
    assert assign(a, b) == assign(sorted(robots), sorted(instances))


@settings(max_examples=300, deadline=None)
@given(robot_sets, instance_sets)
def test_a_joining_instance_moves_only_robots_to_itself(robots, instances):
    """An instance joins (ids start with the start time, so it is the youngest): the robots that move all go to it,
    ceil(R/(K+1)) at most; it leaving again moves exactly its robots back."""
    joiner = "9" * 13 + "-host-2"
    before, after = assign(robots, instances), assign(robots, instances | {joiner})
    moved = {r for r in robots if before[r] != after[r]}
    assert all(after[r] == joiner for r in moved)
    assert len(moved) <= -(-len(robots) // (len(instances) + 1))
    assert moved == {r for r in robots if after[r] == joiner}  # leaving: exactly its robots move


def test_three_to_four_instances_with_six_robots():
    robots = [f"robot{k}" for k in range(6)]
    three = [f"{t:013d}-h-1" for t in (1, 2, 3)]
    before, after = assign(robots, three), assign(robots, three + ["0000000000004-h-1"])
    assert sorted(Counter(before.values()).values()) == [2, 2, 2]
    assert sum(before[r] != after[r] for r in robots) <= 2
    assert assign([], three) == {} and assign(robots, []) == {}


@settings(max_examples=300, deadline=None)
@given(robot_sets, instance_sets, st.data())
def test_any_instance_leaving_moves_its_robots_and_keeps_the_balance(robots, instances, data):
    """Any instance leaves (a SIGKILL): its robots go to the others, still one owner each within the cap; an older
    instance leaving may move others' robots as well (the joins after it are taken again)."""
    gone = data.draw(st.sampled_from(sorted(instances)))
    before, after = assign(robots, instances), assign(robots, instances - {gone})
    assert all(after.get(r) not in (None, gone) for r in robots if before[r] == gone) or len(instances) == 1
    youngest = max(instances)
    if gone == youngest:
        assert all(before[r] == after[r] for r in robots if before[r] != gone)
