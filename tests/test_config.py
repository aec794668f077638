from dataclasses import dataclass, field

import pytest

from uniphys_rl import config as C


@dataclass(frozen=True)
class Opt:
    lr: float = 1e-3
    hidden: tuple[int, ...] = (64, 64)
    name: str | None = None


@dataclass(frozen=True)
class Cfg:
    steps: int = 10
    flag: bool = False
    opt: Opt = field(default_factory=Opt)


def test_defaults_recipe_and_overrides(tmp_path):
    p = tmp_path / "r.yaml"
    p.write_text("steps: 20\nopt:\n  hidden: [8, 4]\n")
    cfg = C.load(Cfg, p, ["opt.lr=1e-4", "flag=true", "opt.name=x"])
    assert cfg == Cfg(steps=20, flag=True, opt=Opt(lr=1e-4, hidden=(8, 4), name="x"))
    assert C.from_dict(Cfg, C.to_dict(cfg)) == cfg  # the saved config rebuilds the same run
    C.save_yaml(cfg, tmp_path / "out.yaml")
    assert C.load(Cfg, tmp_path / "out.yaml") == cfg


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("opt.lrr=1", "unknown key opt.lrr"),
        ("steps=1.5", "steps must be an integer"),
        ("opt.lr=fast", "opt.lr must be a number"),
        ("flag=3", "flag must be true or false"),
        ("opt=3", "opt must be a mapping"),
        ("nokey", "expected key=value"),
    ],
)
def test_bad_overrides_name_the_key(override, message):
    with pytest.raises(C.ConfigError, match=message):
        C.from_dict(Cfg, {}, [override])


def test_bad_recipe_files(tmp_path):
    with pytest.raises(C.ConfigError, match="no such recipe"):
        C.load(Cfg, tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("steps: [1, 2\n")
    with pytest.raises(C.ConfigError, match="not valid YAML"):
        C.load(Cfg, bad)
    typo = tmp_path / "typo.yaml"
    typo.write_text("stepz: 3\n")
    with pytest.raises(C.ConfigError, match=r"typo.yaml: unknown key stepz"):
        C.load(Cfg, typo)
