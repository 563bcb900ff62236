"""The user documentation: the README's worked example runs, and docs/API.md covers the API.

The example is the README's fenced block marked ```` ```python example ````; it asserts on its own
results (convergence, the final rest state, the cost against an independent quadrature and the
momentum bound), so a wrong result fails here.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

import jaxdetumble as jd

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
API = ROOT / "docs" / "API.md"
# Classes whose every public field docs/API.md must name (the result and option types).
DOCUMENTED_FIELDS = (jd.Scenario, jd.Solution, jd.SolveStats, jd.SolverOptions, jd.ArmMotion,
                     jd.ArmMotionOptions, jd.RobotModel, jd.VerifyOptions, jd.VerifyReport)


def public_names():
    """The names ``jaxdetumble/__init__.py`` exports (re-exported ``X as X``)."""
    source = (ROOT / "jaxdetumble" / "__init__.py").read_text()
    return re.findall(r"^from \S+ import (\w+) as \1\b", source, flags=re.M)


def test_readme_example_runs():
    blocks = re.findall(r"^```python example\n(.*?)^```", README.read_text(), flags=re.M | re.S)
    assert len(blocks) == 1, "README.md needs exactly one ```python example block"
    exec(compile(blocks[0], f"{README}:example", "exec"), {"__name__": "readme_example"})


def test_the_readme_links_every_notebook():
    text = README.read_text()
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        assert f"(notebooks/{nb.name})" in text, f"README.md does not link {nb.name}"
    assert "(docs/API.md)" in text


def test_api_reference_names_every_public_name():
    names = public_names()
    assert len(names) >= 25 and "solve" in names and "verify_batch" in names
    headings = set(re.findall(r"^### `(\w+)`", API.read_text(), flags=re.M))
    missing = [n for n in names if n not in headings]
    assert not missing, f"docs/API.md has no section for {missing}"
    stale = sorted(headings - set(names))
    assert not stale, f"docs/API.md documents names jaxdetumble does not export: {stale}"


@pytest.mark.parametrize("cls", DOCUMENTED_FIELDS, ids=lambda c: c.__name__)
def test_api_reference_names_every_field(cls):
    text = API.read_text()
    section = text.split(f"### `{cls.__name__}`", 1)[1].split("\n### ", 1)[0]
    missing = [f.name for f in dataclasses.fields(cls)
               if not f.name.startswith("_") and f"`{f.name}`" not in section]
    assert not missing, f"docs/API.md, section {cls.__name__}: fields {missing} not documented"


def test_benchmark_linear_solver_choices_are_the_methods():
    """benchmarks/batch_throughput.py writes banded.METHODS out (it reads its arguments before
    jax is imported): the two must agree."""
    import argparse

    from benchmarks.batch_throughput import add_option_arguments
    from jaxdetumble import banded

    ap = argparse.ArgumentParser()
    add_option_arguments(ap)
    action = next(a for a in ap._actions if a.dest == "linear_solver")
    assert tuple(action.choices) == banded.METHODS
