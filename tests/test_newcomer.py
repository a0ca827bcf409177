"""What a newcomer's first steps meet, run as the docs print them: the load_policy snippet of
docs/tools.md from a script outside the repository, an env of their own (docs/own_env.md) and
the errors that name the fix."""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

from test_saliency import tiny_run

ROOT = Path(__file__).resolve().parents[1]


def section(page: str, heading: str) -> str:
    """The text of ``docs/<page>`` under ``## <heading>``, up to the next ``## ``."""
    text = (ROOT / "docs" / page).read_text()
    return re.search(rf"\n## {re.escape(heading)}\n(.*?)(?=\n## |\Z)", text, re.S).group(1)


def test_the_load_policy_snippet_runs_from_a_script_outside_the_repository(tmp_path):
    run = tiny_run(tmp_path / "run")
    text = section("tools.md", "A trained policy in another program: `tools/policy.py`")
    command = re.search(r"```bash\n(PYTHONPATH=path/to/repo python path/to/my_script\.py)\n```", text).group(1)
    snippet = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    script = tmp_path / "elsewhere" / "my_script.py"
    script.parent.mkdir()
    script.write_text(snippet.replace('"runs/walker_stand/pixels-r2-small-seed0-cpu"', repr(str(run))))
    assert str(run) in script.read_text() and ROOT not in script.parents
    env = {name: value for name, value in os.environ.items() if name != "PYTHONPATH"}
    # What the page warns of: from the repository root, without PYTHONPATH, `tools` is not found.
    bare = subprocess.run([sys.executable, str(script)], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert bare.returncode == 1 and "No module named 'tools'" in bare.stderr, bare.stderr[-2000:]
    # The page's command, from a folder outside the repository.
    command = (command.replace("path/to/repo", shlex.quote(str(ROOT)))
               .replace(" python ", f" {shlex.quote(sys.executable)} ")
               .replace("path/to/my_script.py", shlex.quote(str(script))))
    result = subprocess.run(["bash", "-c", command], cwd=script.parent, env=env, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert re.fullmatch(r"return -?\d+\.\d\n", result.stdout), result.stdout
