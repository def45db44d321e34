"""The pipeline workers' forecasts: the cost model fitted to a worker's batches, and the expected
wait that the HTTP processes route by."""

from __future__ import annotations

import multiprocessing
import random

import pytest

from puzzles_warp.server import forecast
from puzzles_warp.server.forecast import CostModel, Forecast, expected_wait


def test_the_cost_model_recovers_a_batch_cost_from_batches_of_several_sizes():
    model = CostModel()
    for b in [1, 3, 2, 5, 4, 2, 1, 6, 3] * 4:
        model.observe(b, 0.007 + 0.0023 * b)
    # (exact data: the weighted least squares fit is the line itself, up to rounding)
    assert model.fixed_s == pytest.approx(0.007, abs=1e-9) and model.per_clip_s == pytest.approx(0.0023, abs=1e-9)
    assert model.predict(10) == pytest.approx(0.030, abs=1e-8)


def test_the_cost_model_follows_a_host_that_slows_down():
    model = CostModel()
    for b in [1, 2, 3, 4] * 10:
        model.observe(b, 0.005 + 0.002 * b)
    for b in [1, 2, 3, 4] * 40:  # the host is now twice as slow: the old batches' weight decays
        model.observe(b, 0.010 + 0.004 * b)
    assert model.predict(3) == pytest.approx(0.022, rel=0.02)


def test_batches_of_one_size_keep_the_split_and_match_their_mean():
    model = CostModel(fixed_s=0.010, per_clip_s=0.002)
    for _ in range(30):
        model.observe(3, 0.032)  # a slope cannot be told from one size
    assert model.predict(3) == pytest.approx(0.032, rel=1e-3)
    assert model.fixed_s / model.per_clip_s == pytest.approx(5.0, rel=1e-3)  # the defaults' ratio


def test_a_per_clip_cost_lost_to_noise_comes_back_once_batches_are_of_one_size():
    model = CostModel()
    for b, t in [(1, 0.020), (2, 0.012)] * 10:  # noise: the larger batch was the faster
        model.observe(b, t)
    assert model.per_clip_s == 0.0  # (clamped: a batch never costs less for having more clips)
    for _ in range(40):
        model.observe(3, 0.030)
    assert model.predict(3) == pytest.approx(0.030, rel=0.02)
    assert model.per_clip_s * 3 >= 0.1 * 0.030 * 0.98  # not stuck at 0 (forecast.SHARE_BOUNDS)


def test_noisy_batches_never_give_a_negative_cost():
    rnd = random.Random(3)
    model = CostModel()
    for _ in range(300):
        b = rnd.choice([1, 2])
        model.observe(b, max(0.0, rnd.gauss(0.012, 0.006)))  # pure noise, no slope at all
        assert model.fixed_s >= 0.0 and model.per_clip_s >= 0.0


def test_a_batch_that_prepared_a_scene_does_not_train_the_model():
    shared = forecast.make_shared(multiprocessing.get_context("spawn"), 1)
    f = Forecast(shared, 0, CostModel(fixed_s=0.008, per_clip_s=0.002))
    f.started(2, 10.0)
    f.finished(2, 0.150, typical=False)  # the scene's first batch on this worker
    assert f.model.predict(2) == pytest.approx(0.012) and forecast.costs(shared, 0) == (0.008, 0.002)
    assert shared[0] == 0.0  # (idle again all the same)


def test_the_expected_wait_is_the_rest_of_the_batch_then_one_batch_of_the_queue():
    shared = forecast.make_shared(multiprocessing.get_context("spawn"), 2)
    # Never published (a worker still starting): the defaults.
    assert forecast.costs(shared, 1) == (forecast.DEFAULT_FIXED_S, forecast.DEFAULT_PER_CLIP_S)
    f = Forecast(shared, 0, CostModel(fixed_s=0.008, per_clip_s=0.002))
    assert forecast.costs(shared, 0) == (0.008, 0.002)
    assert forecast.mean_costs(shared, [0, 1]) == pytest.approx((0.009, 0.0025))
    cost = (0.008, 0.002)
    assert expected_wait(shared, 0, 0, 100.0, *cost) == pytest.approx(0.010)  # idle: one batch of one
    f.started(4, 100.0)  # a batch of 4: expected to end at 100.016
    assert expected_wait(shared, 0, 4, 100.004, *cost) == pytest.approx(0.012 + 0.010)
    # Two jobs queued behind it: they and this one make the next batch.
    assert expected_wait(shared, 0, 6, 100.004, *cost) == pytest.approx(0.012 + 0.008 + 3 * 0.002)
    # 14 ms overdue: expected to run half as long again.
    assert expected_wait(shared, 0, 4, 100.030, *cost) == pytest.approx(0.007 + 0.010)
    # Two of the four answered: the worker holds 2 of the batch and 2 queued.
    f.unanswered(2)
    assert expected_wait(shared, 0, 4, 100.004, *cost) == pytest.approx(0.012 + 0.008 + 3 * 0.002)
    f.finished(4, 0.016)
    assert expected_wait(shared, 0, 0, 100.030, *cost) == pytest.approx(0.010)
    assert shared[1] == 0.0 and shared[0] == 0.0  # (idle again: no end, no running batch)
