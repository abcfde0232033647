"""The docs cannot drift from the code: every code block marked `<!-- run -->` runs as shown
(commands with the venv's `qspm`, Python with the venv's interpreter), the ones marked
`<!-- run: stack -->` against a stack this module starts, and `qspm bench report` rewrites a
page's sections as the Benchmarks page says."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from qspm.harness import Running
from tests.conftest import REPO, TABLE1_DEG, TEST_CACHE

DOCS = REPO / "docs"
PORT = 17465
BLOCK = re.compile(r"<!-- run(?:: (\w+))? -->\n```(\w+)\n(.*?)\n```", re.S)
pytestmark = pytest.mark.timeout(300)


def marked_blocks(kind: str | None) -> list[tuple[str, str, str]]:
    """(page, language, code) of every block marked for `kind` (None: no stack needed)."""
    out = []
    for page in [*sorted(DOCS.glob("*.md")), REPO / "README.md"]:
        for m in BLOCK.finditer(page.read_text()):
            if m.group(1) == kind:
                out.append((page.name, m.group(2), m.group(3)))
    return out


def run_block(lang: str, code: str, env: dict) -> list[subprocess.CompletedProcess]:
    bin_dir = str(Path(sys.executable).parent)
    env = dict(env, PATH=bin_dir + os.pathsep + env.get("PATH", ""), QSPM_CACHE_DIR=str(TEST_CACHE))
    if lang == "python":
        return [
            subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=REPO)
        ]
    assert lang == "sh", lang
    done = []
    for line in code.splitlines():
        cmd = line.split("#", 1)[0].strip()
        if cmd:
            done.append(
                subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=120, env=env, cwd=REPO)
            )
    return done


def check(results: list[subprocess.CompletedProcess]) -> None:
    for r in results:
        assert r.returncode == 0, (r.args, r.stdout[-2000:], r.stderr[-2000:])
        if "--json" in " ".join(map(str, r.args)):
            assert json.loads(r.stdout.strip().splitlines()[-1])["ok"] is True, r.stdout


OFFLINE = marked_blocks(None)


@pytest.mark.parametrize(("page", "lang", "code"), OFFLINE, ids=[f"{p}-{k}" for k, (p, _, _) in enumerate(OFFLINE)])
def test_each_offline_example_runs_as_shown(page, lang, code):
    check(run_block(lang, code, dict(os.environ)))


def test_the_examples_against_a_stack_run_as_shown():
    blocks = marked_blocks("stack")
    assert len(blocks) >= 2, "the README and the getting-started page have a remote-client example"
    with Running(PORT, start_deg=list(TABLE1_DEG[0]), insecure=True):
        env = dict(os.environ, QSPM_CONNECT=f"tcp/127.0.0.1:{PORT}")
        for page, lang, code in blocks:
            results = run_block(lang, code, env)
            check(results)
            assert "PlanReply(" in results[-1].stdout, (page, results[-1].stdout[-500:])


def test_every_state_of_both_machines_has_its_row():
    from services.motor_controller import State
    from services.reset_machine import Phase

    text = (DOCS / "architecture.md").read_text()
    for member in [*Phase, *State]:
        assert f"`{member.name}`" in text, member


def test_bench_report_rewrites_only_the_sections_it_ran(tmp_path):
    page, readme = tmp_path / "benchmarks.md", tmp_path / "README.md"
    page.write_text((DOCS / "benchmarks.md").read_text())
    readme.write_text("# x\n<!-- figures -->\nold\n<!-- /figures -->\nrest\n")
    before = page.read_text()
    env = dict(os.environ, QSPM_CACHE_DIR=str(TEST_CACHE))
    argv = [
        sys.executable,
        "-m",
        "qspm",
        "--quiet",
        "bench",
        "report",
        "--quick",
        "--only",
        "ex2",
        "--page",
        str(page),
        "--readme",
        str(readme),
        "--json",
    ]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=240, env=env, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    after = page.read_text()
    ex2 = re.search(r"<!-- bench:ex2 -->\n(.*?)\n<!-- /bench:ex2 -->", after, re.S).group(1)
    assert "| RRT-Connect alone |" in ex2 and "qspm bench report --quick" in ex2
    others = lambda t: re.sub(r"<!-- bench:ex2 -->.*?<!-- /bench:ex2 -->", "", t, flags=re.S)  # noqa: E731
    assert others(after) == others(before)  # every other section as it was
    fig = readme.read_text()
    assert "Ex1: RRT-Connect time / ours" not in fig and fig.endswith("<!-- /figures -->\nrest\n")


def test_the_shipped_foxglove_layout_is_the_generated_one_and_names_served_topics():
    """docs/foxglove-layout.json is what `qspm-viz --layout` prints (regenerated, never edited),
    and every topic its panels read is one the viz service and `qspm record scene` write."""
    import json
    import re

    from services.keys import MESSAGE_OF_KEY
    from services.scene import TOPICS
    from services.viz_layout import layout_json

    shipped = (REPO / "docs" / "foxglove-layout.json").read_text()
    assert shipped == layout_json("qspm1"), "regenerate: qspm-viz --layout > docs/foxglove-layout.json"
    text = json.dumps(json.loads(shipped))
    served = set(TOPICS.values()) | {f"qspm/qspm1/{k}" for k in MESSAGE_OF_KEY}
    named = set(re.findall(r'"(/[a-z_]+(?:/[a-z_]+)*)"', text)) | set(re.findall(r'\\"(qspm/[a-z0-9_/]+)\\"', text))
    assert named and named <= served, named - served
    assert {TOPICS["mechanism"], TOPICS["boundary"], TOPICS["log"], "qspm/qspm1/encoders/measured_js"} <= named
