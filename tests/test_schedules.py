"""Scheduling matrices: the worked examples of DESIGN.md section 6 and their general rules."""

from __future__ import annotations

import math

import pytest
import torch

from uniphys_rl.behavior import schedules as sch


def _check_shape_rules(m: torch.Tensor, steps: int, idle_rows: bool = False) -> None:
    assert m.dtype == torch.long
    assert (m[0] == steps).all(), "a fresh plan starts from pure noise"
    assert (m[-1] == 0).all(), "and ends clean"
    assert not (m[-2] == 0).all(), "no wasted row at the end"
    assert (m[1:] <= m[:-1]).all(), "levels never increase"
    assert ((m[:-1] - m[1:]) <= 1).all(), "one sampling level per call"
    if not idle_rows:
        assert ((m[1:] != m[:-1]).any(dim=1)).all(), "every call changes something"
    sch.validate_schedule(m, steps)


def test_gradual_worked_example_h8_s5():
    m = sch.pyramid(8, 5, 1)
    # 12 model calls (S + H - 1), 13 rows with the starting one
    assert m.shape == (13, 8)
    assert sch.num_calls(m) == 12 == 5 + 8 - 1
    for r in range(m.shape[0]):
        for t in range(8):
            assert m[r, t] == min(max(5 + t - r, 0), 5)
    assert m[1].tolist() == [4, 5, 5, 5, 5, 5, 5, 5]
    assert m[5].tolist() == [0, 1, 2, 3, 4, 5, 5, 5]
    assert m[11].tolist() == [0, 0, 0, 0, 0, 0, 0, 1]
    _check_shape_rules(m, 5)


@pytest.mark.parametrize("horizon", [1, 2, 5, 8, 13, 28])
@pytest.mark.parametrize("steps", [1, 2, 5])
@pytest.mark.parametrize("u", [0.0, 0.5, 1.0, 1.5, 2.0, 3.0])
def test_pyramid_row_count_formula(horizon, steps, u):
    m = sch.pyramid(horizon, steps, u)
    # rows until every token is clean: S + floor((H-1) u) + 1, whatever u
    assert m.shape == (steps + math.floor((horizon - 1) * u) + 1, horizon)
    t = torch.arange(horizon)
    r = torch.arange(m.shape[0])[:, None]
    offsets = torch.floor(t * u).long()
    assert torch.equal(m, (steps + offsets - r).clamp(0, steps))
    # each row a model call, unless a token lags its predecessor by more than S levels
    # (u > S): then some rows change nothing, and the sampler skips them
    max_gap = int((offsets[1:] - offsets[:-1]).max()) if horizon > 1 else 0
    if max_gap <= steps:
        assert sch.num_calls(m) == m.shape[0] - 1 == steps + math.floor((horizon - 1) * u)
    else:
        assert sch.num_calls(m) < m.shape[0] - 1
    _check_shape_rules(m, steps, idle_rows=max_gap > steps)


@pytest.mark.parametrize("horizon,steps", [(1, 5), (8, 5), (28, 5), (6, 3)])
def test_full_sequence(horizon, steps):
    m = sch.full_sequence(horizon, steps)
    assert m.shape == (steps + 1, horizon)
    assert sch.num_calls(m) == steps
    assert torch.equal(m, torch.arange(steps, -1, -1)[:, None].expand(-1, horizon))
    assert torch.equal(m, sch.pyramid(horizon, steps, 0))


@pytest.mark.parametrize("horizon,steps", [(8, 5), (3, 2), (28, 5), (1, 4)])
def test_autoregressive_starts_a_token_when_its_predecessor_is_clean(horizon, steps):
    m = sch.autoregressive(horizon, steps)
    assert torch.equal(m, sch.pyramid(horizon, steps, steps))
    assert sch.num_calls(m) == horizon * steps
    _check_shape_rules(m, steps)
    for r in range(1, m.shape[0]):
        for t in range(1, horizon):
            if m[r, t] < steps:  # token t has started by row r ...
                assert m[r - 1, t - 1] == 0  # ... so token t-1 was clean before that call
        # one token in flight at a time
        assert int(((m[r] > 0) & (m[r] < steps)).sum()) <= 1


def test_autoregressive_worked_example():
    assert sch.autoregressive(3, 2).tolist() == [
        [2, 2, 2],
        [1, 2, 2],
        [0, 2, 2],
        [0, 1, 2],
        [0, 0, 2],
        [0, 0, 1],
        [0, 0, 0],
    ]


@pytest.mark.parametrize("horizon", [1, 2, 7, 8, 28])
@pytest.mark.parametrize("u", [0.0, 1.0, 2.0])
def test_trapezoid_is_a_symmetric_pyramid(horizon, u):
    steps = 5
    m = sch.trapezoid(horizon, steps, u)
    assert torch.equal(m, m.flip(1)), "symmetric"
    mid = (horizon - 1) // 2
    assert m.shape == (steps + math.floor(mid * u) + 1, horizon)
    _check_shape_rules(m, steps)
    # the left half is the pyramid
    half = sch.pyramid(mid + 1, steps, u)
    assert torch.equal(m[:, : mid + 1], half)


def test_trapezoid_worked_example_h8_s5():
    m = sch.trapezoid(8, 5)
    assert m[1].tolist() == [4, 5, 5, 5, 5, 5, 5, 4]  # both ends first
    assert m[4].tolist() == [1, 2, 3, 4, 4, 3, 2, 1]
    assert m[7].tolist() == [0, 0, 0, 1, 1, 0, 0, 0]  # the middle last
    assert sch.num_calls(m) == 8


def test_design_table_costs():
    # text control: h=4, H=8, autoregressive, S=5 -> 40 calls (x2 with CFG batched in one)
    assert sch.num_calls(sch.make_schedule("autoregressive", 8, 5)) == 40
    # goal / velocity / obstacle: H=28, gradual u=1 -> 32 calls; full-sequence -> 5
    assert sch.num_calls(sch.make_schedule("gradual", 28, 5)) == 32
    assert sch.num_calls(sch.make_schedule("full_sequence", 28, 5)) == 5


def test_make_schedule_names():
    for name in sch.SCHEDULES + ("gradual", "full", "ar"):
        m = sch.make_schedule(name, 6, 3)
        sch.validate_schedule(m, 3)
    with pytest.raises(ValueError, match="unknown schedule 'zigzag'.*pyramid"):
        sch.make_schedule("zigzag", 6, 3)


def test_bad_arguments():
    with pytest.raises(ValueError, match="horizon"):
        sch.pyramid(0, 5)
    with pytest.raises(ValueError, match="sampling levels"):
        sch.full_sequence(4, 0)
    with pytest.raises(ValueError, match="uncertainty"):
        sch.pyramid(4, 5, -1)


def test_validate_schedule_rejects():
    good = sch.pyramid(4, 3)
    sch.validate_schedule(good, 3)
    with pytest.raises(ValueError, match="rows >= 2"):
        sch.validate_schedule(good[:1], 3)
    with pytest.raises(ValueError, match="integer"):
        sch.validate_schedule(good.float(), 3)
    with pytest.raises(ValueError, match=r"\[0, 2\]"):
        sch.validate_schedule(good, 2)
    bad = good.clone()
    bad[2, 0] = 3
    with pytest.raises(ValueError, match="increase"):
        sch.validate_schedule(bad, 3)
    with pytest.raises(ValueError, match="last row"):
        sch.validate_schedule(good[:-1], 3)


def test_ddim_levels():
    assert sch.ddim_levels(5, 50).tolist() == [0, 10, 20, 29, 39, 49]
    assert torch.equal(sch.ddim_levels(49, 50), torch.arange(50))
    for steps in (1, 2, 5, 10, 49):
        lv = sch.ddim_levels(steps, 50)
        assert lv[0] == 0 and lv[-1] == 49 and (lv[1:] > lv[:-1]).all()
    with pytest.raises(ValueError, match="K-1"):
        sch.ddim_levels(50, 50)
    m = sch.pyramid(8, 5)
    d = sch.to_diffusion_levels(m, 5, 50)
    assert d.shape == m.shape and d[0].eq(49).all() and d[-1].eq(0).all()
    assert d[5].tolist() == [0, 10, 20, 29, 39, 49, 49, 49]
