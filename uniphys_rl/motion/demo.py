"""Procedural demo motions: walks, a jog, side steps, turns and standing on the built-in body.

These clips are the default data of every recipe, so that the whole pipeline runs on a fresh
machine without motion capture. They are synthetic, not motion capture.

How a clip is made (everything vectorised over time, float64):

1. A gait phase drives both feet (the right foot half a cycle after the left). Each stance of a
   foot is one footstep, placed on the floor where the nominal pelvis path (constant velocity
   in the heading frame, constant yaw rate) is at the middle of that stance.
2. During stance the foot stays on its footstep: flat, or rolled about the heel edge after heel
   strike and about the toe joint before toe-off (the toe box stays flat on the floor), so the
   contact point never slides. During swing the ankle follows a Hermite curve from lift-off to
   the next touchdown (matching the velocities of the rolls at both ends, plus a downward
   touchdown speed) and a clearance bump that peaks early in the swing.
3. The pelvis follows the path with lateral sway, rotation, obliquity and tilt. Its height is
   a smoothed minimum of a preferred height (with its own bob) and, for each foot, the highest
   at which the foot is reachable with at least ``knee_min_rad`` of knee flexion: it dips in
   double support and never over-stretches a leg.
4. Analytic leg IK (knee hinge from the hip-ankle distance, hip rotation with the knee axis
   along the foot's lateral axis, ankle from the foot orientation) gives the leg rotations;
   spine, head and arms follow phase-based curves (counter-rotation, arm swing).

Every clip is periodic in its joint angles with a period of a whole number of frames.

Example:
    >>> from uniphys_rl.motion.demo import demo_motion
    >>> m = demo_motion("demo/walk", seconds=2.0)
    >>> m.num_frames, m.labels[0].text
    (61, 'walk forward')
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, fields, replace

import torch
import torch.nn.functional as F

from ..character.skeleton import default_skeleton
from ..rotations import (
    euler_xyz_to_quat,
    matrix_to_quat,
    quat_apply,
    quat_apply_inverse,
    quat_conj,
    quat_from_yaw,
    quat_mul,
    quat_normalize,
)
from .clip import LabelSegment, Motion

__all__ = ["DEMO_CLIPS", "GaitParams", "DEMO_PARAMS", "demo_motion", "demo_motions"]

_F64 = torch.float64
_SOFTMIN_M = 0.004  # soft-minimum length of the pelvis height (m)
_SIDES = (("L", 1.0), ("R", -1.0))  # side name and sign of its lateral direction


@dataclass(frozen=True)
class GaitParams:
    """Parameters of one procedural clip. Angles in radians, lengths in metres.

    Attributes:
        label: the clip's text label.
        period_s: gait cycle (two steps); ``0`` makes a standing clip.
        duty: fraction of the cycle each foot is on the floor (< 0.5 gives a flight phase).
        velocity_mps: pelvis velocity ``(forward, left)`` in the heading frame.
        yaw_rate_dps: heading rate, degrees per second (positive turns left).
        step_width_m: lateral distance of each ankle from the pelvis path.
        foot_x_m: forward offset of the ankle from the pelvis at mid-stance.
        swing_height_m: extra ankle lift in swing; swing_skew moves its peak earlier (< 1).
        touchdown_mps: downward speed of the ankle just before touchdown.
        land_pitch_rad: foot pitch at touchdown (< 0: toe up, rolls over the heel; > 0: toe first).
        off_pitch_rad: foot pitch at lift-off (> 0: heel up, rolls over the toe; < 0: over the heel).
        heel_frac, toe_frac: fractions of stance spent rolling after touchdown / before lift-off.
        knee_min_rad: least knee flexion of any leg: the pelvis is never higher than that allows.
        stance_knee_rad: knee flexion of a vertical leg at the preferred pelvis height.
        height_smooth_s: half-window of the smoothing of the pelvis height.
        bob_m: oscillation of the preferred height (twice a cycle); > 0 highest at mid-stance
            (walking), < 0 lowest at mid-stance (running). Walking bob comes mostly from the
            legs' reach in double support.
        sway_m: lateral pelvis sway toward the stance foot.
        pelvis_yaw_rad, pelvis_roll_rad: pelvis rotation with the legs, hip drop on the swing side.
        pelvis_tilt_rad, trunk_lean_rad: forward tilt of the pelvis and lean of the spine.
        arm_swing_rad: shoulder swing amplitude; arm_down_rad: shoulder adduction from the T-pose.
        elbow_rad, elbow_swing_rad: mean elbow flexion and its swing.
        breath_rad: chest pitch of breathing (standing only: it would break the gait's period);
            breath_period_s its period.
        jitter: relative per-seed variation of cadence, speed, width and upper-body amplitudes.
    """

    label: str
    period_s: float = 1.0
    duty: float = 0.6
    velocity_mps: tuple[float, float] = (1.3, 0.0)
    yaw_rate_dps: float = 0.0
    step_width_m: float = 0.085
    foot_x_m: float = -0.1
    swing_height_m: float = 0.06
    swing_skew: float = 0.6
    touchdown_mps: float = 0.15
    land_pitch_rad: float = -0.2
    off_pitch_rad: float = 1.1
    heel_frac: float = 0.1
    toe_frac: float = 0.45
    knee_min_rad: float = 0.06
    stance_knee_rad: float = 0.2
    height_smooth_s: float = 0.06
    bob_m: float = 0.015
    sway_m: float = 0.02
    pelvis_yaw_rad: float = 0.08
    pelvis_roll_rad: float = 0.04
    pelvis_tilt_rad: float = 0.05
    trunk_lean_rad: float = 0.03
    arm_swing_rad: float = 0.26
    arm_down_rad: float = 1.46
    elbow_rad: float = 0.3
    elbow_swing_rad: float = 0.1
    breath_rad: float = 0.0
    breath_period_s: float = 4.0
    jitter: float = 0.03


_WALK = GaitParams("walk forward")
_SIDE = dict(
    period_s=0.9, duty=0.65, step_width_m=0.16, foot_x_m=-0.03, swing_height_m=0.05,
    land_pitch_rad=0.0, off_pitch_rad=0.1, knee_min_rad=0.1, bob_m=0.01, sway_m=0.0,
    pelvis_yaw_rad=0.0, pelvis_roll_rad=0.02, trunk_lean_rad=0.02, arm_swing_rad=0.06,
    arm_down_rad=1.35, elbow_rad=0.25, elbow_swing_rad=0.04,
)  # fmt: skip
_TURN = dict(
    period_s=0.9, duty=0.68, velocity_mps=(0.0, 0.0), step_width_m=0.09, foot_x_m=-0.035,
    swing_height_m=0.05, land_pitch_rad=0.0, off_pitch_rad=0.12, knee_min_rad=0.1, bob_m=0.008,
    sway_m=0.012, pelvis_yaw_rad=0.0, pelvis_roll_rad=0.02, arm_swing_rad=0.06,
    elbow_swing_rad=0.04,
)  # fmt: skip
_WALK_TURN = dict(period_s=1.1, velocity_mps=(1.15, 0.0), step_width_m=0.09)

DEMO_PARAMS: dict[str, GaitParams] = {
    "demo/walk": _WALK,
    "demo/slow_walk": replace(
        _WALK, label="walk forward slowly", period_s=1.25, velocity_mps=(0.75, 0.0), duty=0.65,
        foot_x_m=-0.07, swing_height_m=0.05, land_pitch_rad=-0.15, off_pitch_rad=0.8,
        pelvis_yaw_rad=0.05, arm_swing_rad=0.16, elbow_swing_rad=0.06,
    ),
    "demo/jog": replace(
        _WALK, label="jog forward", period_s=0.7, duty=0.36, velocity_mps=(2.5, 0.0),
        step_width_m=0.07, foot_x_m=-0.12, swing_height_m=0.16, land_pitch_rad=-0.08,
        off_pitch_rad=1.0, heel_frac=0.15, toe_frac=0.5, knee_min_rad=0.25, stance_knee_rad=0.6,
        touchdown_mps=0.5, height_smooth_s=0.03, bob_m=-0.03, sway_m=0.008, pelvis_yaw_rad=0.1,
        pelvis_roll_rad=0.05, pelvis_tilt_rad=0.1, trunk_lean_rad=0.12, arm_swing_rad=0.5,
        elbow_rad=1.45, elbow_swing_rad=0.2,
    ),
    "demo/walk_backward": replace(
        _WALK, label="walk backward", period_s=1.1, duty=0.62, velocity_mps=(-0.8, 0.0),
        step_width_m=0.09, foot_x_m=0.0, swing_height_m=0.07, swing_skew=0.9, land_pitch_rad=0.3,
        off_pitch_rad=-0.12, heel_frac=0.15, toe_frac=0.15, bob_m=0.01, height_smooth_s=0.1,
        pelvis_yaw_rad=0.05, pelvis_tilt_rad=0.03, trunk_lean_rad=0.0, arm_swing_rad=0.15,
        elbow_swing_rad=0.05,
    ),
    "demo/sidestep_left": replace(
        _WALK, label="sidestep to the left", velocity_mps=(0.0, 0.42), **_SIDE
    ),
    "demo/sidestep_right": replace(
        _WALK, label="sidestep to the right", velocity_mps=(0.0, -0.42), **_SIDE
    ),
    "demo/turn_left": replace(_WALK, label="turn left in place", yaw_rate_dps=60.0, **_TURN),
    "demo/turn_right": replace(_WALK, label="turn right in place", yaw_rate_dps=-60.0, **_TURN),
    "demo/walk_turn_left": replace(
        _WALK, label="walk forward while turning left", yaw_rate_dps=35.0, **_WALK_TURN
    ),
    "demo/walk_turn_right": replace(
        _WALK, label="walk forward while turning right", yaw_rate_dps=-35.0, **_WALK_TURN
    ),
    "demo/idle": replace(
        _WALK, label="stand idle", period_s=0.0, duty=1.0, velocity_mps=(0.0, 0.0),
        step_width_m=0.1, foot_x_m=-0.03, knee_min_rad=0.04, stance_knee_rad=0.0, bob_m=0.002,
        sway_m=0.012, pelvis_yaw_rad=0.02, pelvis_roll_rad=0.01, pelvis_tilt_rad=0.04,
        trunk_lean_rad=0.02, arm_swing_rad=0.03, arm_down_rad=1.45, elbow_rad=0.2,
        elbow_swing_rad=0.03, breath_rad=0.02,
    ),
}  # fmt: skip

DEMO_CLIPS: tuple[str, ...] = tuple(DEMO_PARAMS)

_JITTERED = ("velocity_mps", "step_width_m", "swing_height_m", "arm_swing_rad", "elbow_rad")


def _jittered(p: GaitParams, name: str, seed: int) -> GaitParams:
    """Small deterministic per-(clip, seed) variation; the cadence scales with the speed."""
    rng = random.Random(f"{name}:{seed}")
    scale = {f.name: 1.0 + p.jitter * (2.0 * rng.random() - 1.0) for f in fields(p)}
    speed = scale["velocity_mps"]
    out = {}
    for key in _JITTERED:
        val = getattr(p, key)
        out[key] = (
            tuple(v * scale[key] for v in val) if isinstance(val, tuple) else val * scale[key]
        )
    # a faster walk takes both longer and quicker steps
    out["period_s"] = p.period_s / math.sqrt(speed)
    out["yaw_rate_dps"] = p.yaw_rate_dps * scale["yaw_rate_dps"]
    out["breath_period_s"] = p.breath_period_s * scale["breath_period_s"]
    return replace(p, **out)


# ------------------------------------------------------------------------------- small helpers
def _smoothstep(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _hermite(p0, v0, p1, v1, u: torch.Tensor, duration: float) -> torch.Tensor:
    """Cubic Hermite from ``(p0, v0)`` to ``(p1, v1)`` (velocities per second) at ``u in [0, 1]``."""
    u2, u3 = u * u, u * u * u
    return (
        (2 * u3 - 3 * u2 + 1) * p0
        + (u3 - 2 * u2 + u) * duration * v0
        + (-2 * u3 + 3 * u2) * p1
        + (u3 - u2) * duration * v1
    )


def _euler(x, y, z) -> torch.Tensor:
    """Quaternions from intrinsic-XYZ angles given as tensors/floats broadcast together."""
    x, y, z = torch.broadcast_tensors(*(torch.as_tensor(a, dtype=_F64) for a in (x, y, z)))
    return euler_xyz_to_quat(torch.stack((x, y, z), -1))


def _rot2d(yaw: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack((c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]), -1)


class _Body:
    """The numbers of the built-in body that the generator needs (float64)."""

    def __init__(self):
        sk = default_skeleton()
        off = sk.offsets(dtype=_F64)
        self.names = sk.names
        self.legs = {}
        for side in "LR":
            ankle = sk.bodies[sk.index(f"{side}_Ankle")].geom
            toe = sk.bodies[sk.index(f"{side}_Toe")].geom
            a_c, a_h = torch.tensor(ankle.pos, dtype=_F64), torch.tensor(ankle.size, dtype=_F64)
            toe_off = off[sk.index(f"{side}_Toe")]
            toe_bottom = toe_off[2] + toe.pos[2] - toe.size[2]
            self.legs[side] = dict(
                hip=off[sk.index(f"{side}_Hip")],
                thigh=off[sk.index(f"{side}_Knee")],
                shin=off[sk.index(f"{side}_Ankle")],
                # sole depth below the ankle origin (ankle and toe boxes share their bottom)
                sole=float(-min(a_c[2] - a_h[2], toe_bottom)),
                toe=torch.tensor([toe_off[0], 0.0, toe_off[2]], dtype=_F64),
                heel=torch.tensor([a_c[0] - a_h[0], 0.0, a_c[2] - a_h[2]], dtype=_F64),
            )


# --------------------------------------------------------------------------------- the feet
def _pivot(beta: torch.Tensor, leg: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Ankle offset ``p - Ry(beta) p`` (foot-yaw frame) rolling about the toe joint (``beta > 0``)
    or the heel edge (``beta < 0``), and its derivative by ``beta``; both ``(..., 3)``."""
    p = torch.where((beta >= 0)[..., None], leg["toe"], leg["heel"])
    c, s = torch.cos(beta), torch.sin(beta)
    x, z = p[..., 0], p[..., 2]
    rotated = torch.stack((x * c + z * s, torch.zeros_like(c), -x * s + z * c), -1)
    d_rot = torch.stack((-x * s + z * c, torch.zeros_like(c), -x * c - z * s), -1)
    return p - rotated, -d_rot


def _stance_pitch(s: torch.Tensor, p: GaitParams) -> tuple[torch.Tensor, torch.Tensor]:
    """Foot pitch over stance ``s in [0, 1]`` and its derivative by ``s``.

    The roll after touchdown starts fast and settles (``(1 - h)^2``); the roll before lift-off
    starts slowly and speeds up (``x^2``).
    """
    h = (s / p.heel_frac).clamp(0.0, 1.0)
    x = ((s - (1.0 - p.toe_frac)) / p.toe_frac).clamp(0.0, 1.0)
    beta = p.land_pitch_rad * (1.0 - h) ** 2 + p.off_pitch_rad * x * x
    d_beta = -2.0 * p.land_pitch_rad * (1.0 - h) / p.heel_frac
    d_beta = torch.where(s < p.heel_frac, d_beta, 0.0) + 2.0 * p.off_pitch_rad * x / p.toe_frac
    return beta, d_beta


class _Path:
    """Nominal pelvis path: constant velocity in the heading frame and constant yaw rate."""

    def __init__(self, p: GaitParams):
        self.v = torch.tensor(p.velocity_mps, dtype=_F64)
        self.omega = math.radians(p.yaw_rate_dps)

    def yaw(self, t: torch.Tensor) -> torch.Tensor:
        return self.omega * t

    def xy(self, t: torch.Tensor) -> torch.Tensor:
        if abs(self.omega) < 1e-9:
            return t[..., None] * self.v
        w = self.omega
        s_int = torch.sin(w * t) / w  # integral of cos(w t)
        c_int = (1.0 - torch.cos(w * t)) / w  # integral of sin(w t)
        vx, vy = self.v
        return torch.stack((vx * s_int - vy * c_int, vx * c_int + vy * s_int), -1)


def _footstep(k: torch.Tensor, p: GaitParams, path: _Path, side: float, offset: float):
    """World xy ``(..., 2)`` and yaw of footstep ``k`` of a foot (placed at mid-stance)."""
    t_mid = (k + 0.5 * p.duty - offset) * p.period_s  # phase of the foot = t / period + offset
    yaw = path.yaw(t_mid)
    local = torch.stack(
        (torch.full_like(t_mid, p.foot_x_m), torch.full_like(t_mid, side * p.step_width_m)), -1
    )
    return path.xy(t_mid) + _rot2d(yaw, local), yaw


def _stance_pose(k, s, p, path, leg, side, offset):
    """Ankle position, foot yaw, pitch and ankle velocity (by ``s``) on footstep ``k``."""
    xy, yaw = _footstep(k, p, path, side, offset)
    beta, d_beta = _stance_pitch(s, p)
    off, d_off = _pivot(beta, leg)
    q_yaw = quat_from_yaw(yaw)
    pos = torch.cat((xy, torch.full_like(yaw[..., None], leg["sole"])), -1)
    pos = pos + quat_apply(q_yaw, off)
    return pos, yaw, beta, quat_apply(q_yaw, d_off * d_beta[..., None]), d_beta


def _foot_track(t: torch.Tensor, p: GaitParams, path: _Path, leg: dict, side: float, phase0):
    """Ankle world position ``(T, 3)``, foot rotation ``(T, 4)``, foot yaw ``(T,)``, toe pitch
    ``(T,)`` (relative to the ankle) and stance mask ``(T,)`` of one foot."""
    if p.period_s <= 0:  # standing: both feet flat on their first footstep all clip long
        k = torch.zeros_like(t)
        pos, yaw, _, _, _ = _stance_pose(k, k + 0.5, p, path, leg, side, 0.0)
        rot = quat_from_yaw(yaw)
        return pos, rot, yaw, torch.zeros_like(t), torch.ones_like(t, dtype=torch.bool)
    offset = phase0 + (0.0 if side > 0 else 0.5)  # the right foot half a cycle later
    phi = t / p.period_s + offset
    k = torch.floor(phi)
    frac = phi - k
    stance = frac < p.duty
    s = (frac / p.duty).clamp(0.0, 1.0)
    pos_st, yaw_st, beta_st, _, _ = _stance_pose(k, s, p, path, leg, side, offset)

    # swing from the end of footstep k to the start of footstep k + 1
    u = ((frac - p.duty) / (1.0 - p.duty)).clamp(0.0, 1.0)
    d_sw = (1.0 - p.duty) * p.period_s
    d_st = p.duty * p.period_s
    one = torch.ones_like(t)
    pos0, yaw0, beta0, vel0, dbeta0 = _stance_pose(k, one, p, path, leg, side, offset)
    pos1, yaw1, beta1, vel1, dbeta1 = _stance_pose(k + 1, 0 * one, p, path, leg, side, offset)
    vel0, dbeta0, vel1, dbeta1 = vel0 / d_st, dbeta0 / d_st, vel1 / d_st, dbeta1 / d_st
    vel1[:, 2] -= p.touchdown_mps  # the foot comes down onto the floor
    pos_sw = _hermite(pos0, vel0, pos1, vel1, u[:, None], d_sw)
    # clearance peaks early in swing (heel up behind), the leg then reaches forward low
    pos_sw[:, 2] += p.swing_height_m * torch.sin(math.pi * u**p.swing_skew) ** 2
    beta_sw = _hermite(beta0, dbeta0, beta1, dbeta1, u, d_sw)
    yaw_sw = yaw0 + (yaw1 - yaw0) * _smoothstep(u)

    pos = torch.where(stance[:, None], pos_st, pos_sw)
    yaw = torch.where(stance, yaw_st, yaw_sw)
    beta = torch.where(stance, beta_st, beta_sw)
    # the toe box stays flat while the foot rolls over it, then eases back to neutral in swing
    toe_st = -beta_st.clamp_min(0.0)
    hold = 1.0 - _smoothstep(u / 0.6) + _smoothstep((u - 0.6) / 0.4)
    toe_sw = -beta_sw.clamp_min(0.0) * hold.clamp(0.0, 1.0)
    toe = torch.where(stance, toe_st, toe_sw)
    return pos, quat_mul(quat_from_yaw(yaw), _euler(0.0, beta, 0.0)), yaw, toe, stance


# ------------------------------------------------------------------------------------ the IK
def _knee_angle(dist: torch.Tensor, thigh: torch.Tensor, shin: torch.Tensor) -> torch.Tensor:
    """Knee flexion (about y, > 0 bends) that puts the ankle ``dist`` from the hip."""
    ax, ay, az = thigh
    bx, by, bz = shin
    a_cos, a_sin = ax * bx + az * bz, ax * bz - az * bx
    k = 0.5 * (dist**2 - thigh.dot(thigh) - shin.dot(shin)) - ay * by
    r = math.hypot(float(a_cos), float(a_sin))
    return math.atan2(float(a_sin), float(a_cos)) + torch.acos((k / r).clamp(-1.0, 1.0))


def _leg_reach(theta: float, thigh: torch.Tensor, shin: torch.Tensor) -> float:
    c, s = math.cos(theta), math.sin(theta)
    bx, by, bz = (float(v) for v in shin)
    rotated = torch.tensor([bx * c + bz * s, by, -bx * s + bz * c], dtype=_F64)
    return float((thigh + rotated).norm())


def _frame(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Orthonormal frame ``(..., 3, 3)`` with columns: ``a``, ``b`` made orthogonal to it, cross."""
    e1 = a / a.norm(dim=-1, keepdim=True)
    e2 = b - (b * e1).sum(-1, keepdim=True) * e1
    e2 = e2 / e2.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return torch.stack((e1, e2, torch.linalg.cross(e1, e2, dim=-1)), -1)


def _leg_ik(root_pos, root_rot, leg, ankle_pos, ankle_rot, foot_yaw):
    """Local rotations ``(T, 4)`` of hip, knee and ankle reaching an ankle pose exactly."""
    v = quat_apply_inverse(root_rot, ankle_pos - root_pos) - leg["hip"]
    theta = _knee_angle(v.norm(dim=-1), leg["thigh"], leg["shin"])
    knee = _euler(0.0, theta, 0.0)
    chain = leg["thigh"] + quat_apply(knee, leg["shin"].expand_as(v))
    e_y = torch.tensor([0.0, 1.0, 0.0], dtype=_F64).expand_as(v)
    knee_axis = quat_apply_inverse(root_rot, quat_apply(quat_from_yaw(foot_yaw), e_y))
    hip_m = _frame(v, knee_axis) @ _frame(chain, e_y).transpose(-1, -2)
    hip = matrix_to_quat(hip_m)
    ankle = quat_mul(quat_conj(quat_mul(root_rot, quat_mul(hip, knee))), ankle_rot)
    return hip, knee, ankle, theta


# ------------------------------------------------------------------------------- the clip
def _smooth_below(z: torch.Tensor, half_width: int) -> torch.Tensor:
    """A smooth curve never above ``z (T,)``: a moving minimum, then a Hann-window average of
    the same half-width (the first and last ``2 * half_width`` samples see the clip's ends)."""
    if half_width < 1:
        return z
    k = 2 * half_width + 1
    low = -F.max_pool1d(-z[None, None], k, stride=1, padding=half_width)[0, 0]
    w = torch.hann_window(k + 2, periodic=False, dtype=z.dtype)[1:-1]
    pad = F.pad(low[None, None], (half_width, half_width), mode="replicate")
    return F.conv1d(pad, (w / w.sum())[None, None])[0, 0]


def _pelvis_height(t, p, body, feet, root_xy, root_rot, bob) -> torch.Tensor:
    """Pelvis height ``(T,)``: below the preferred height and below the highest height at
    which each foot is reached with ``knee_min_rad`` of knee flexion, smooth."""
    heights = []
    for side in "LR":
        leg = body.legs[side]
        reach = _leg_reach(p.knee_min_rad, leg["thigh"], leg["shin"])
        hip_w = quat_apply(root_rot, leg["hip"].expand(len(t), 3))
        hip_w[:, :2] += root_xy
        e = feet[side][0] - hip_w
        horiz = (e[:, 0] ** 2 + e[:, 1] ** 2).clamp_max(reach**2)
        heights.append(e[:, 2] + torch.sqrt(reach**2 - horiz))
    leg = body.legs["L"]
    stand = leg["sole"] - float(leg["hip"][2])
    stand += _leg_reach(p.stance_knee_rad, leg["thigh"], leg["shin"])
    heights.append(stand + p.bob_m * bob)
    soft_min = -_SOFTMIN_M * torch.logsumexp(-torch.stack(heights) / _SOFTMIN_M, dim=0)
    fps = 1.0 / float(t[1] - t[0])
    return _smooth_below(soft_min, int(round(p.height_smooth_s * fps)))


def _generate(name: str, p: GaitParams, seconds: float, fps: float, seed: int) -> Motion:
    body = _Body()
    n = int(round(seconds * fps)) + 1
    pad = 2 * int(round(p.height_smooth_s * fps)) + 1  # extra frames for the smoothing
    t = torch.arange(-pad, n + pad, dtype=_F64) / fps
    if p.period_s > 0:  # a whole number of frames per cycle: exactly periodic joint angles
        p = replace(p, period_s=max(round(p.period_s * fps), 8) / fps)
    phase0 = random.Random(f"{name}:{seed}:phase").random()
    path = _Path(p)
    psi = path.yaw(t)
    feet = {side: _foot_track(t, p, path, body.legs[side], sgn, phase0) for side, sgn in _SIDES}

    # gait signals: s_l = +1 when the left foot is ahead; sway toward the stance foot
    if p.period_s > 0:
        ang = 2 * math.pi * (t / p.period_s + phase0 - 0.5 * p.duty)
        speed = math.hypot(*p.velocity_mps)
        ahead = p.velocity_mps[0] / speed if speed > 1e-6 else 0.0
        s_l, sway, bob = -torch.sin(ang), torch.cos(ang), torch.cos(2 * ang)
    else:  # standing: slow weight shifts
        ahead, s_l = 1.0, 0.35 * torch.sin(2 * math.pi * t / 7.7)
        sway = torch.sin(2 * math.pi * (t / 6.3 + phase0))
        bob = torch.cos(2 * math.pi * t / p.breath_period_s)
    s_r = -s_l
    breath = torch.sin(2 * math.pi * t / p.breath_period_s)

    # pelvis: the path, sway in the heading frame, rotation, then the height
    lateral = torch.stack((torch.zeros_like(t), p.sway_m * sway), -1)
    root_xy = path.xy(t) + _rot2d(psi, lateral)
    pelvis_yaw = psi + p.pelvis_yaw_rad * ahead * s_r
    roll = p.pelvis_roll_rad * sway
    root_rot = quat_mul(quat_from_yaw(pelvis_yaw), _euler(roll, p.pelvis_tilt_rad, 0.0))
    root_z = _pelvis_height(t, p, body, feet, root_xy, root_rot, bob)
    root_pos = torch.cat((root_xy, root_z[:, None]), -1)

    local = torch.zeros(len(t), len(body.names), 4, dtype=_F64)
    local[..., 0] = 1.0
    local[:, 0] = root_rot
    idx = {nm: i for i, nm in enumerate(body.names)}
    knees = []
    for side, _ in _SIDES:
        pos, rot, yaw, toe, _ = feet[side]
        hip, knee, ankle, theta = _leg_ik(root_pos, root_rot, body.legs[side], pos, rot, yaw)
        local[:, idx[f"{side}_Hip"]] = hip
        local[:, idx[f"{side}_Knee"]] = knee
        local[:, idx[f"{side}_Ankle"]] = ankle
        local[:, idx[f"{side}_Toe"]] = _euler(0.0, toe, 0.0)
        knees.append(theta[pad : pad + n])

    # spine counter-rotates the pelvis; the head keeps a level, forward gaze
    twist = pelvis_yaw - psi
    for nm in ("Torso", "Spine", "Chest"):
        pitch = p.trunk_lean_rad / 3.0 + (p.breath_rad * breath if nm == "Chest" else 0.0)
        local[:, idx[nm]] = _euler(-roll / 3.0, pitch, -0.5 * twist)
    head_pitch = -(p.pelvis_tilt_rad + p.trunk_lean_rad) / 2.0 - 0.5 * p.breath_rad * breath
    head_yaw = 0.25 * twist
    if p.period_s <= 0:
        head_yaw = head_yaw + 0.04 * torch.sin(2 * math.pi * (t / 9.1 + phase0))
    for nm in ("Neck", "Head"):
        local[:, idx[nm]] = _euler(0.0, head_pitch, head_yaw)

    # arms: lowered from the T-pose, swinging against the leg of their own side
    for (side, sgn), fwd in zip(_SIDES, (s_r, s_l), strict=True):
        fwd = p.arm_swing_rad * ahead * fwd
        elbow = p.elbow_rad + p.elbow_swing_rad * fwd / max(p.arm_swing_rad, 1e-6)
        local[:, idx[f"{side}_Shoulder"]] = _euler(-sgn * p.arm_down_rad, 0.0, -sgn * fwd)
        local[:, idx[f"{side}_Elbow"]] = _euler(0.0, 0.0, -sgn * elbow)
        local[:, idx[f"{side}_Wrist"]] = _euler(0.0, 0.0, -sgn * 0.1)

    knees = torch.stack(knees)
    meta = {
        "generator": "uniphys_rl.motion.demo",
        "synthetic": True,
        "seed": int(seed),
        "period_s": float(p.period_s),
        "cycle_frames": int(round(p.period_s * fps)),
        # the left foot's gait phase at frame i is i / cycle_frames + phase_left (mod 1); it is
        # on the floor while the phase is below duty; the right foot is half a cycle later
        "phase_left": float(phase0),
        "duty": float(p.duty),
        "knee_range_rad": [float(knees.min()), float(knees.max())],
    }
    return Motion(
        name=name,
        root_pos=root_pos[pad : pad + n].float(),
        local_rot=quat_normalize(local[pad : pad + n]).float(),
        fps=float(fps),
        source=f"procedural:{name}",
        labels=[LabelSegment(0.0, (n - 1) / fps, p.label)],
        meta=meta,
    )


def demo_motion(name: str, seconds: float = 6.0, fps: float = 30.0, seed: int = 0) -> Motion:
    """One procedural demo clip.

    Args:
        name: one of :data:`DEMO_CLIPS` (e.g. ``"demo/walk"``).
        seconds: clip duration; the clip has ``round(seconds * fps) + 1`` frames.
        fps: frame rate.
        seed: per-clip variation (cadence, speed, widths, starting phase); the same seed gives
            the same clip.

    Returns:
        A validated :class:`Motion` with one label segment over the whole clip.
    """
    if name not in DEMO_PARAMS:
        raise ValueError(f"unknown demo clip {name!r}; valid names: {', '.join(DEMO_CLIPS)}")
    if not (fps > 0 and seconds * fps >= 1):
        raise ValueError(f"need fps > 0 and at least 2 frames, got {seconds=} {fps=}")
    params = _jittered(DEMO_PARAMS[name], name, seed)
    return _generate(name, params, seconds, fps, seed).validate()


def demo_motions(seconds: float = 6.0, fps: float = 30.0, seed: int = 0) -> list[Motion]:
    """All :data:`DEMO_CLIPS`, in that order (see :func:`demo_motion`)."""
    return [demo_motion(name, seconds, fps, seed) for name in DEMO_CLIPS]
