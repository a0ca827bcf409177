"""The docs name only what exists: every `module.name` and `test_file.test_name` on
docs/method.md resolves, and the README's relative links point at files of the repository."""

import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def resolve(dotted: str):
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for attr in parts[cut:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(dotted)


def test_every_name_on_the_method_page_exists():
    text = (ROOT / "docs" / "method.md").read_text()
    names = set(re.findall(r"`([a-z_][a-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)+)`", text))
    names = {name for name in names if not name.endswith(".py")}
    assert len(names) > 40
    for name in sorted(names):
        if name.startswith("test_"):
            module, _, test = name.partition(".")
            source = (ROOT / "tests" / f"{module}.py").read_text()
            assert re.search(rf"^def {test}\(", source, re.M), f"docs/method.md names a missing test {name}"
        else:
            resolve(name)  # raises for a missing module or attribute


@pytest.mark.parametrize("page", ["README.md", *sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md"))])
def test_relative_links_point_at_files(page):
    text = (ROOT / page).read_text()
    for target in re.findall(r"\]\(([^)#:\s]+)(?:#[^)]*)?\)", text):
        assert (ROOT / page).parent.joinpath(target).exists(), f"{page} links to missing {target}"
