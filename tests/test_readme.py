"""The README's Python quick start runs as written."""

import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def quickstart() -> str:
    with open(os.path.join(ROOT, "README.md")) as f:
        text = f.read()
    match = re.search(r"<!-- quickstart -->\n```python\n(.*?)\n```", text, re.S)
    assert match, "README.md has no quick start block"
    return match.group(1)


def test_the_readme_quick_start_runs_as_written(tmp_path):
    code = quickstart()
    env = {**os.environ, "MUJOCO_GL": "disable", "PYTHONPATH": ROOT}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout
    assert "deterministic return per latent:" in out
    assert re.search(r"latent 2 on the barrier: -\d", out)
    assert re.search(r"selected latent [0-4] reported -\d", out)
    run = tmp_path / "runs" / "quickstart" / "smerl-s0"
    assert (run / "final.json").exists() and (run / "checkpoints" / "policy.pt").exists()
