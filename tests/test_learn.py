"""EM recovering known beam- and endpoint-model parameters from samples drawn from the models; the angle bins."""

import math

import numpy as np
import pytest

from fieldloc.matching.learn import (
    beam_mean_log_likelihood,
    bin_index,
    endpoint_densities,
    incidence_deg,
    learn_endpoint_parameters,
    learn_intrinsic_parameters,
    merge_sparse_bins,
)


def _draw_beams(rng, z_star, w, sigma, lam, max_range):
    """Ranges drawn from the four-part mixture at expected ranges z_star (N,)."""
    n = len(z_star)
    part = rng.choice(4, size=n, p=w)
    r = np.empty(n)
    hit = np.flatnonzero(part == 0)
    r[hit] = rng.normal(z_star[hit], sigma)
    while True:  # p_hit is the Gaussian truncated to [0, max_range]
        bad = hit[(r[hit] < 0) | (r[hit] > max_range)]
        if not len(bad):
            break
        r[bad] = rng.normal(z_star[bad], sigma)
    short = np.flatnonzero(part == 1)  # exponential truncated to [0, z*], by its inverse CDF
    u = rng.uniform(size=len(short))
    r[short] = -np.log(1 - u * (1 - np.exp(-lam * z_star[short]))) / lam
    r[part == 2] = max_range
    r[part == 3] = rng.uniform(0, max_range, np.count_nonzero(part == 3))
    return r


def test_em_recovers_the_beam_model():
    rng = np.random.default_rng(1)
    max_range = 50.0
    z_star = rng.uniform(2.0, 45.0, 40_000)
    truth = dict(z_hit=0.6, z_short=0.15, z_max=0.05, z_rand=0.2, sigma_hit=0.3, lambda_short=0.2)
    w = [truth[k] for k in ("z_hit", "z_short", "z_max", "z_rand")]
    r = _draw_beams(rng, z_star, w, truth["sigma_hit"], truth["lambda_short"], max_range)
    fit = learn_intrinsic_parameters(r, z_star, max_range)  # from the book-like start 0.7/0.1/0.1/0.1, 0.5 m, 0.1
    for k in ("z_hit", "z_short", "z_max", "z_rand"):
        assert fit[k] == pytest.approx(truth[k], abs=0.01), k
    assert fit["sigma_hit"] == pytest.approx(0.3, rel=0.03)
    assert fit["lambda_short"] == pytest.approx(0.2, rel=0.1)
    assert sum(fit[k] for k in ("z_hit", "z_short", "z_max", "z_rand")) == pytest.approx(1.0)
    # a maximum: at least as likely as the truth on its own data, and more so than the book's start
    assert fit["log_likelihood"] >= beam_mean_log_likelihood(r, z_star, truth, max_range)
    start = dict(z_hit=0.7, z_short=0.1, z_max=0.1, z_rand=0.1, sigma_hit=0.5, lambda_short=0.1)
    assert fit["log_likelihood"] > beam_mean_log_likelihood(r, z_star, start, max_range) + 0.1


def test_em_recovers_the_endpoint_model():
    rng = np.random.default_rng(2)
    z_max, truncation, sigma, z_hit = 80.0, 0.75, 0.12, 0.8
    n = 100_000
    hit = rng.uniform(size=n) < z_hit
    d = np.where(hit, np.abs(rng.normal(0, sigma, n)), rng.uniform(0, z_max, n))
    d = np.minimum(d, truncation)  # the field saturates
    fit = learn_endpoint_parameters(d, truncation, z_max)
    assert fit["z_hit"] == pytest.approx(z_hit, abs=0.005)
    assert fit["z_rand"] == pytest.approx(1 - z_hit, abs=0.005)
    assert fit["sigma_hit"] == pytest.approx(sigma, rel=0.01)


def test_endpoint_density_integrates_to_one_with_its_censored_mass():
    d = np.linspace(0, 0.75, 300_001)[:-1]
    p = endpoint_densities(d, 0.15, 0.75, 80.0)
    inside = p.sum(axis=0) * (d[1] - d[0])
    censored = endpoint_densities(np.array([0.75]), 0.15, 0.75, 80.0)[0]
    assert inside + censored == pytest.approx([1.0, 1.0], abs=1e-4)


def test_incidence_and_bins():
    u = np.array([[1.0, 0, 0], [1, 1, 0], [0, 0, -2], [1, 0, 0]])
    g = np.array([[-1.0, 0, 0], [0, 1, 0], [0.0, 0, 1], [0, 0, 0]])
    a = incidence_deg(u, g)
    assert a[:3] == pytest.approx([0.0, 45.0, 0.0]) and math.isnan(a[3])
    edges = [0, 15, 30, 45, 60, 75, 90]
    assert bin_index(np.array([0.0, 14.9, 15.0, 89.0, 90.0, np.nan]), edges).tolist() == [0, 0, 1, 5, 5, -1]


def test_sparse_bins_merge_with_their_smaller_neighbour():
    edges, messages = merge_sparse_bins([0, 15, 30, 45, 60, 75, 90], [500, 30, 600, 10, 700, 800], 100)
    # 45-60 (10) joins 30-45 (600, smaller than 700), then 15-30 (30) joins 0-15 (500 < 610)
    assert edges == [0, 30, 60, 75, 90]
    assert len(messages) == 2 and "45-60 deg has 10 samples" in messages[0] and "30-45" in messages[0]
    assert "15-30 deg has 30 samples" in messages[1] and "0-15" in messages[1]
    assert merge_sparse_bins([0, 45, 90], [5, 3], 100)[0] == [0, 90]  # all too few: one bin
    assert merge_sparse_bins([0, 45, 90], [500, 300], 100) == ([0, 45, 90], [])
