"""Optional: a body of a given SMPL shape (``betas``) through the ``smplx`` package.

The built-in body needs no SMPL files. With a user's SMPL model files, the joint offsets of a
specific shape come from SMPL's joint regressor; geoms are scaled along each bone.

    pip install "uniphys-rl[smpl]"
    # SMPL model files (registration required): https://smpl.is.tue.mpg.de
    #   MODEL_DIR/smpl/SMPL_NEUTRAL.pkl   (and/or SMPL_MALE.pkl, SMPL_FEMALE.pkl)

Example:
    >>> from uniphys_rl.character.smpl_body import skeleton_from_smpl  # doctest: +SKIP
    >>> sk = skeleton_from_smpl("~/models", betas=[0.5, -1.0], gender="neutral")  # doctest: +SKIP
    >>> build_model(HumanoidCfg(), sk)  # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

import torch

from .skeleton import SMPL_JOINT_NAMES, SMPL_PARENTS, Skeleton, default_skeleton

__all__ = ["skeleton_from_smpl", "SmplFilesError"]

_GENDERS = ("neutral", "male", "female")


class SmplFilesError(RuntimeError):
    """The SMPL model files or the ``smplx`` package are not available."""


def _model_file(model_dir: Path, gender: str) -> Path:
    name = f"SMPL_{gender.upper()}.pkl"
    for cand in (model_dir / "smpl" / name, model_dir / name):
        if cand.is_file():
            return cand
    raise SmplFilesError(
        f"{model_dir}: no {name} found. Download the SMPL model files (SMPL_python_v.1.1.0, free "
        f"registration) from https://smpl.is.tue.mpg.de and put {name} at {model_dir / 'smpl' / name}"
    )


def skeleton_from_smpl(
    model_dir: str | Path, betas: Sequence[float], gender: str = "neutral"
) -> Skeleton:
    """The built-in body with the joint offsets of SMPL shape ``betas``.

    Args:
        model_dir: folder holding ``smpl/SMPL_{GENDER}.pkl``.
        betas: up to 10 shape coefficients.
        gender: ``"neutral"``, ``"male"`` or ``"female"``.

    Raises:
        SmplFilesError: ``smplx`` is not installed or the model file is missing (the message says
            what to install or download and where to put it).
    """
    if gender not in _GENDERS:
        raise ValueError(f"gender must be one of {_GENDERS}, got {gender!r}")
    model_dir = Path(model_dir).expanduser()
    path = _model_file(model_dir, gender)
    try:
        import smplx
    except ImportError:
        raise SmplFilesError(
            "the smplx package is needed for custom body shapes: pip install 'uniphys-rl[smpl]'"
        ) from None
    b = torch.zeros(1, 10)
    bt = torch.as_tensor(list(betas), dtype=torch.float32)[:10]
    b[0, : bt.numel()] = bt
    smpl = smplx.create(
        str(path.parent.parent if path.parent.name == "smpl" else path.parent),
        model_type="smpl",
        gender=gender,
        betas=b,
    )
    with torch.no_grad():
        joints = smpl(betas=b).joints[0, :24].double()  # (24, 3) in SMPL's Y-up canonical frame
    # SMPL axes (x left, y up, z forward) -> ours (x forward, y left, z up)
    joints = joints[:, [2, 0, 1]]
    sk = default_skeleton()
    offsets = torch.zeros(24, 3, dtype=torch.float64)
    for j, p in enumerate(SMPL_PARENTS):
        if p >= 0:
            offsets[sk.index(SMPL_JOINT_NAMES[j])] = joints[j] - joints[p]
    tag = hashlib.sha1(bt.numpy().tobytes()).hexdigest()[:8]
    return sk.with_offsets(offsets, name=f"smpl_{gender}_{tag}")
