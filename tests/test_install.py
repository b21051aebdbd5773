"""A plain ``pip install .`` runs every command: the dev extras (test and benchmark tools) are
never needed at run time."""
from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def dev_only_modules() -> list[str]:
    """Import names of the ``[dev]`` extra's packages that the runtime dependencies do not bring."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {"pytest": "pytest", "pytest-timeout": "pytest_timeout", "pytest-xdist": "xdist", "embreex": "embreex",
             "mcap-ros2-support": "mcap_ros2", "pyoctomap": "pyoctomap",
             "rtree": "rtree", "ruff": "ruff"}
    dev = [re.split(r"[<>=\[ ]", d)[0] for d in meta["optional-dependencies"]["dev"]]
    missing = [d for d in dev if d not in names]
    assert not missing, f"name the import of the new dev packages {missing} here"
    return [names[d] for d in dev]


@pytest.mark.slow
def test_every_command_runs_without_the_dev_extras(tmp_path):
    blocked = dev_only_modules()
    script = textwrap.dedent(f"""
        import importlib.abc, sys
        BLOCKED = {blocked!r}

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ModuleNotFoundError(f"dev-only module {{name}} imported at run time")

        sys.meta_path.insert(0, Block())
        for m in list(sys.modules):
            if m.split(".")[0] in BLOCKED:
                del sys.modules[m]
        from gapperc.cli import main

        t = {str(tmp_path)!r}
        spec = t + "/spec.toml"
        open(spec, "w").write('[dataset]\\nepisodes = 1\\nmax_steps = 5\\ngrid_sources = ["gt", "lidar"]\\n')
        for argv in (["make-world", "--set", "smoke", "--out", t + "/W"],
                     ["raycast-world", t + "/W/smoke_000.json", "--duration", "0.3", "--out", t + "/c.npz"],
                     ["fuse", t + "/c.npz", "--world", t + "/W/smoke_000.json", "--out", t + "/g.npz"],
                     ["record", t + "/W/smoke_000.json", "--seconds", "0.3", "--out", t + "/bag"],
                     ["bag-to-grid", t + "/bag", "--out", t + "/b.npz"],
                     ["render-grid", t + "/W", "--out", t + "/png"],
                     ["build-dataset", spec, "--out", t + "/ds"]):
            rc = main(argv)
            if rc:
                sys.exit(f"{{argv[0]}} exited {{rc}}")
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    for f in ("c.npz", "g.npz", "g.metrics.json", "b.npz", "png/smoke_002.png", "ds/manifest.json"):
        assert (tmp_path / f).is_file(), f


def test_stages_import_only_upstream():
    """docs/design.md: a stage imports only the stages upstream of it (world → sensors → perception
    → sim → bags → dataset → learn → evaluate), nothing imports ``evaluate`` or the CLI, the modules
    at the bottom of the package import no stage, and no two modules import each other, at any depth
    (a lazy import inside a function included)."""
    import ast

    order = ["world", "sensors", "perception", "sim", "bags", "dataset", "learn", "evaluate"]
    bottom = {"robot", "grid", "limits", "files", "render", "errors", "config", "choices", "parallel", "stats",
              "seeds", "workers", "models", "options", "console"}
    edges: dict[str, set[str]] = {}
    for path in sorted((ROOT / "gapperc").rglob("*.py")):
        rel = path.relative_to(ROOT / "gapperc")
        stage = rel.parts[0].removesuffix(".py")
        module = "gapperc." + ".".join(rel.with_suffix("").parts).removesuffix(".__init__")
        imported, modules = set(), set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("gapperc."):
                imported.add(node.module.split(".")[1])
                modules.add(node.module)
            elif isinstance(node, ast.Import):
                imported |= {a.name.split(".")[1] for a in node.names if a.name.startswith("gapperc.")}
                modules |= {a.name for a in node.names if a.name.startswith("gapperc.")}
        edges[module] = modules - {module}
        if stage not in ("evaluate", "cli", "commands"):
            assert not imported & {"evaluate", "cli", "commands"}, \
                f"{rel} imports {imported & {'evaluate', 'cli', 'commands'}}"
        if stage in bottom:
            assert imported <= bottom, f"{rel} (bottom of the package) imports the stage(s) {imported - bottom}"
        if stage in order:
            later = set(order[order.index(stage) + 1:]) & imported
            assert not later, f"{rel} ({stage}) imports the downstream stage(s) {later}"
    for a, outs in edges.items():
        for b in outs:
            assert a not in edges.get(b, set()), f"{a} and {b} import each other"


def test_choices_match_what_the_stages_accept():
    """The command line's enums (gapperc/choices.py) name exactly what the stages accept."""
    from gapperc.bags.types import DISTROS
    from gapperc.choices import Distro, Preset, ReturnMode, values
    from gapperc.sensors.noise import ODOMETRY_PRESETS, PRESETS
    from gapperc.sensors.vlp16 import RETURN_MODES

    assert values(Preset) == tuple(PRESETS) == tuple(ODOMETRY_PRESETS)
    assert set(values(Distro)) == set(DISTROS) - {"noetic"}
    assert set(values(ReturnMode)) == set(RETURN_MODES) | {"single"}


def test_help_text_keeps_its_brackets():
    """Option help is printed as written: rich markup once ate every ``[...]`` in it (the install
    hint ``gapperc[ray]`` and each ``[default: ...]``)."""
    import os
    import re
    import subprocess
    import sys

    for cmd, needles in ((["build-dataset"], ["pip install 'gapperc[ray]'", "[default: a local Ray"]),
                         (["evaluate"], ["[default: the recommended one for the grid source]", "[default: 30]"])):
        r = subprocess.run([sys.executable, "-m", "gapperc.cli", *cmd, "--help"], capture_output=True, text=True,
                           env={**os.environ, "COLUMNS": "200"})
        assert r.returncode == 0, r.stderr
        text = re.sub(r"\s+", " ", r.stdout)
        for needle in needles:
            assert needle in text, (needle, r.stdout)


@pytest.mark.slow
def test_an_install_elsewhere_has_the_registry_and_evaluates_on_its_defaults(tmp_path):
    """A non-editable install into another folder, run far from the source tree: `gapperc models`
    lists the registry with the recommended models shipped, and Table I runs on the defaults."""
    import shutil

    target, work, src = tmp_path / "site", tmp_path / "work", tmp_path / "src"
    work.mkdir()
    # the package's sources alone (a checkout's build/ folder could hold files of an older build)
    skip = shutil.ignore_patterns(".*", "build", "*.egg-info", "__pycache__", "*.run", "tests", "tools", "results",
                                  "docs", "datasets")
    shutil.copytree(ROOT, src, ignore=skip)
    r = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target",
                        str(target), str(src)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    shipped = sorted(p.name for p in (target / "gapperc" / "models").glob("*.pt"))
    assert shipped and all(not (target / "gapperc" / "models" / f"{n}.run").exists() for n in shipped)
    env = {**__import__("os").environ, "PYTHONPATH": str(target)}
    where = subprocess.run([sys.executable, "-c", "import gapperc; print(gapperc.__file__)"], capture_output=True,
                           text=True, cwd=work, env=env)
    assert where.stdout.startswith(str(target)), where
    r = subprocess.run([sys.executable, "-m", "gapperc.cli", "models"], capture_output=True, text=True, cwd=work,
                       env=env)
    assert r.returncode == 0, r.stderr
    recommended = [ln.split()[1] for ln in r.stdout.splitlines() if ln.startswith(" * ")]
    index = tomllib.loads((ROOT / "policies" / "index.toml").read_text())
    kept = {n for n, e in index.items() if not e["recommended"] and not e.get("archived")}  # a selector's gap policy
    assert sorted(f"{n}.pt" for n in {*recommended, *kept}) == shipped
    assert "(archive, repository only)" in r.stdout  # the others are listed, not shipped
    r = subprocess.run([sys.executable, "-m", "gapperc.cli", "evaluate", "--modes", "auto", "--worlds", "test",
                        "--trials", "2", "--grid-source", "gt", "--out", "x"], capture_output=True, text=True, cwd=work,
                       env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((work / "x" / "summary.json").read_text())
    assert s["modes"]["auto"]["trials"] == 2 and s["gap_policy"] == "policies/gap_policy_gt_cmd_long.pt"
    assert s["selector"] == "policies/selector_rl.pt"
