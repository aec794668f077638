"""tools/import_motions.py: one bad file never stops an import; each gets one clear line."""

import subprocess
import sys
from pathlib import Path

import numpy as np

from uniphys_rl.motion import MotionLib

REPO = Path(__file__).resolve().parents[1]
TOOL = REPO / "tools" / "import_motions.py"

GOOD_BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT LeftUpLeg
  {
    OFFSET 1 0 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    End Site
    {
      OFFSET 0 -1 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 0 0 0 0 0 0 0 0
0 0 0 0 0 0 0 0
"""


def _run(*args):
    return subprocess.run(
        [sys.executable, str(TOOL), *map(str, args)], capture_output=True, text=True, timeout=600
    )


def _bad_files(d: Path) -> dict[str, str]:
    (d / "empty.bvh").write_text("")
    (d / "channels.bvh").write_text(GOOD_BVH)  # second frame has 8 numbers, the hierarchy says 9
    np.savez(d / "noposes.npz", trans=np.zeros((10, 3)), mocap_framerate=120.0)
    np.savez(
        d / "shape.npz", poses=np.zeros((10, 50)), trans=np.zeros((10, 3)), mocap_framerate=120.0
    )
    poses = np.zeros((10, 156))
    poses[3, 5] = np.nan
    np.savez(d / "nan.npz", poses=poses, trans=np.zeros((10, 3)), mocap_framerate=120.0)
    (d / "clip.fbx").write_text("binary")
    return {
        "empty.bvh": "empty",
        "channels.bvh": "",
        "noposes.npz": "poses",
        "shape.npz": "",
        "nan.npz": "NaN",
        "clip.fbx": "unknown extension",
    }


def test_bad_files_each_get_one_line_and_the_rest_imports(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    expect = _bad_files(src)
    files = [src / n for n in expect]
    res = _run("demo", *files, "--out", tmp_path / "lib")
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr
    failed = [ln for ln in res.stderr.splitlines() if ln.startswith("FAILED ")]
    assert len(failed) == len(expect), res.stderr
    for name, word in expect.items():
        line = next(ln for ln in failed if name in ln)
        assert word.lower() in line.lower(), line
    lib = MotionLib.load(tmp_path / "lib")
    assert lib.num_motions == 11  # the demo clips made it in


def test_nothing_imported_and_existing_output(tmp_path):
    (tmp_path / "empty.bvh").write_text("")
    res = _run(tmp_path / "empty.bvh", "--out", tmp_path / "lib")
    assert (
        res.returncode == 2
        and "nothing was imported" in res.stderr
        and "Traceback" not in res.stderr
    )
    (tmp_path / "lib").mkdir()
    res = _run("demo", "--out", tmp_path / "lib")
    assert res.returncode == 2 and "exists" in res.stderr


def test_real_cmu_folder_imports(cmu_dir, tmp_path):
    res = _run(cmu_dir, "--out", tmp_path / "cmu", "--json", tmp_path / "summary.json")
    assert res.returncode == 0, res.stderr
    lib = MotionLib.load(tmp_path / "cmu")
    assert lib.num_motions == len(list(cmu_dir.glob("*.bvh")))
    assert all(lib.labels(i) for i in range(lib.num_motions))  # the CMU index beside the clips
