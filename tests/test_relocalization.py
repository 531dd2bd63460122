"""Monte Carlo localisation and the tracking state machine (LOST, RELOCALISING, kidnap recovery) on a simulated
street with exact poses, and the particle filter's parts against their formulas."""

import math

import numpy as np
import pytest

from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.localizer import Localizer
from fieldloc.matching.particles import ParticleFilter, kld_bound, low_variance_sampler
from fieldloc.matching.recovery import Recovery
from fieldloc.matching.relocalizer import Relocalizer
from fieldloc.matching.se3 import pose_error
from fieldloc.matching.states import State
from fieldloc.service.config import Config

CONFIG = Config()


@pytest.fixture(scope="module")
def street(sim_street):
    ds, _, field, ground = sim_street
    return ds, field, ground


def test_low_variance_sampler_draws_each_index_its_share():
    rng = np.random.default_rng(3)
    w = rng.uniform(0.0, 1.0, 50) ** 3
    n = 1000
    counts = np.bincount(low_variance_sampler(w, n, rng), minlength=50)
    # one comb over the cumulative weights: every index is drawn floor or ceil of n times its share
    share = n * w / w.sum()
    assert np.all(counts >= np.floor(share)) and np.all(counts <= np.ceil(share))
    assert counts.sum() == n


def test_kld_bound_against_its_formula():
    # k = 101 bins, epsilon 0.05, z 2.326: 100 / 0.1 * (1 - 2/900 + sqrt(2/900) 2.326)^3
    expected = 1000.0 * (1.0 - 2.0 / 900.0 + math.sqrt(2.0 / 900.0) * 2.326) ** 3
    assert kld_bound(101, 0.05, 2.326) == pytest.approx(expected, rel=1e-12)
    assert kld_bound(1, 0.05, 2.326) == 1.0
    assert np.all(np.diff(kld_bound(np.arange(2, 500), 0.05, 2.326)) > 0)


def test_particles_start_on_free_ground_and_leave_it_without_weight(street):
    ds, field, ground = street
    pf = ParticleFilter(field, ground, CONFIG)
    pf.start()
    assert len(pf.particles) == CONFIG.mcl.particles_global and ground.is_free(pf.particles[:, :2]).all()
    near = ds.poses[1]
    pf.start(near, 10.0)
    assert np.all(np.hypot(*(pf.particles[:, :2] - near[:2, 3]).T) <= 10.0)
    pf.particles[:5, :2] = ground.origin - 100.0  # off the map
    pf.weigh(np.array([[5.0, 0.0, 0.0], [0.0, 5.0, -1.0]]), np.eye(3), 1.7)
    assert np.all(np.isneginf(pf.log_weights[:5])) and np.isfinite(pf.log_weights[5:]).all()


def test_mcl_localises_with_no_prior_and_confirms_before_tracking(street):
    ds, field, ground = street
    recovery = Recovery(Localizer(field, CONFIG), Relocalizer(field, ground, CONFIG), CONFIG)
    states = []
    for i in range(1, len(ds), 2):
        est = recovery.step(ds.scan(i), name=ds.name(i))
        states.append(recovery.state)
        if recovery.state == State.TRACKING:
            break
    assert recovery.state == State.TRACKING, recovery.reason
    meters, degrees = pose_error(ds.poses[i], est.T_map_lidar)
    assert meters < 0.05 and degrees < 0.5
    # the candidate's own scan is RELOCALISING; TRACKING only after a scan tracked from it passes the checks
    assert states[-2] == State.RELOCALISING and len(states) >= 2
    assert [(t.before, t.after) for t in recovery.transitions] == [(State.WAITING_FOR_POSE, State.RELOCALISING),
                                                                   (State.RELOCALISING, State.TRACKING)]


def test_kidnap_is_lost_relocalised_and_never_tracking_wrong(street):
    ds, field, ground = street
    recovery = Recovery(Localizer(field, CONFIG), Relocalizer(field, ground, CONFIG), CONFIG)
    recovery.reset(ds.poses[1])
    stream = list(range(1, 17, 2)) + list(range(37, 17, -2))  # 36 m forward, then driving back from 72 m
    for k, i in enumerate(stream):
        est = recovery.step(ds.scan(i), name=ds.name(i), stamp=0.2 * k)
        if recovery.state == State.TRACKING:
            meters, degrees = pose_error(ds.poses[i], est.T_map_lidar)
            assert meters < 1.0 and degrees < 5.0, f"scan {i} TRACKING {meters:.2f} m, {degrees:.1f} deg off"
    steps = [(t.before, t.after) for t in recovery.transitions]
    assert steps[:4] == [(State.WAITING_FOR_POSE, State.TRACKING), (State.TRACKING, State.LOST),
                         (State.LOST, State.RELOCALISING), (State.RELOCALISING, State.TRACKING)], recovery.transitions
    assert recovery.transitions[1].reason.startswith(("inlier fraction", "score"))
    assert recovery.state == State.TRACKING


@pytest.mark.parametrize("search", [False, True])
def test_a_rejected_candidate_stays_relocalising(street, search):
    ds, field, ground = street
    config = Config.model_validate({"recovery": {"search": search}})
    recovery = Recovery(Localizer(field, config), Relocalizer(field, ground, config), config)
    i = 1
    while recovery._confirm == 0 and i < len(ds):
        recovery.step(ds.scan(i), name=ds.name(i))
        i += 2
    assert recovery.state == State.RELOCALISING and recovery._confirm  # a candidate, not yet confirmed
    est = recovery.step(ds.scan(39), name=ds.name(39))  # the confirming scan is from far away: the checks fail
    assert recovery.state == State.RELOCALISING and all(t.after != State.TRACKING for t in recovery.transitions)
    if search:  # the search, started over on that scan, finds it at once: a new candidate, to be confirmed
        assert recovery.reason == "candidate from bnb, to be confirmed"
        assert pose_error(ds.poses[39], est.T_map_lidar)[0] < 0.1
    else:
        assert est is None and recovery.reason.startswith("candidate rejected")


def test_without_initial_pose_or_ground(street):
    ds, field, _ = street
    manual = Config.model_validate({"recovery": {"auto": False}})
    with pytest.raises(FieldlocError) as e:
        Recovery(Localizer(field, manual), None, manual).step(ds.scan(1))
    assert e.value.code == "NO_INITIAL_POSE"
    with pytest.raises(FieldlocError) as e:
        Recovery(Localizer(field, CONFIG), None, CONFIG).relocalize()
    assert e.value.code == "RELOCALISE_UNAVAILABLE"


@pytest.mark.slow
def test_lost_for_one_scan_comes_back_and_an_initial_pose_ends_a_relocalisation(street):
    ds, field, ground = street
    recovery = Recovery(Localizer(field, CONFIG), Relocalizer(field, ground, CONFIG), CONFIG)
    recovery.reset(ds.poses[1])
    recovery.step(ds.scan(1), name="1", stamp=0.0)
    rng = np.random.default_rng(0)
    scan = ds.scan(3)
    clutter = rng.uniform(-30.0, 30.0, (2 * len(scan), 3))  # points where the map has nothing: inliers fall
    est = recovery.step(np.concatenate([scan, clutter]), name="3", stamp=0.2)
    assert recovery.state == State.LOST and recovery.reason.startswith("inlier fraction")
    assert pose_error(ds.poses[3], est.T_map_lidar)[0] < 0.2  # the pose itself is fine: the next scan passes
    recovery.step(ds.scan(5), name="5", stamp=0.4)
    assert recovery.state == State.TRACKING
    recovery.relocalize(reason="asked")
    assert recovery.state == State.RELOCALISING
    recovery.reset(ds.poses[7])
    assert recovery.state == State.TRACKING and recovery.reason == "initial pose"
    assert [(t.before, t.after) for t in recovery.transitions] == [
        (State.WAITING_FOR_POSE, State.TRACKING), (State.TRACKING, State.LOST), (State.LOST, State.TRACKING),
        (State.TRACKING, State.RELOCALISING), (State.RELOCALISING, State.TRACKING)]
