"""The README's user-code block runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the blocks write under runs/, as in a user's folder
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README has no python block"
    namespace = {"__name__": "readme"}  # the blocks build on each other, as a reader's session does
    for code in blocks:
        exec(compile(code, str(README), "exec"), namespace)


def test_quick_start_has_two_commands():
    text = README.read_text()
    qs = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    cmds = re.findall(r"```bash\n(.*?)```", qs, flags=re.S)[0].strip().splitlines()
    assert len(cmds) == 2
    ci = (README.parent / ".ci" / "run").read_text()
    assert cmds[1].strip() in ci  # CI runs the README's test command
