"""The registry (policies/index.toml) against the models' own cards, checkpoints and TOMLs, and the
names every command that takes a checkpoint accepts."""
from __future__ import annotations

import json
import subprocess
import tomllib
from pathlib import Path

import pytest
import torch

from gapperc.errors import ConfigError
from gapperc.learn.registry import ROLES, models, recommended, resolve
from helpers import cli, refused

POLICIES = Path(__file__).resolve().parents[1] / "policies"
SOURCES = ("gt", "gt+noise", "lidar")


def _toml(name: str) -> Path:
    return next((p for p in (POLICIES / f"{name}.toml", POLICIES / "archive" / f"{name}.toml") if p.is_file()),
                POLICIES / f"{name}.toml")


def _chain(name: str, ck: dict) -> list[str]:
    """The ``init`` chain, oldest first: the checkpoint's own training config, then each ancestor's
    TOML while the tree still has one."""
    out, init = [], ck["train"].get("init", "")
    while init:
        cur = Path(init).stem
        out.insert(0, cur)
        init = tomllib.loads(_toml(cur).read_text()).get("init", "") if _toml(cur).is_file() else ""
    return out


def test_every_committed_model_is_in_the_index_as_its_card_describes_it():
    """policies/ holds the recommended models and the gap policies recommended selectors run over,
    policies/archive/ the ones a committed result needs, and the index lists exactly these, each where
    it lies, as its checkpoint and card describe it."""
    committed = sorted(p.stem for p in POLICIES.glob("*.pt"))
    archived = sorted(p.stem for p in (POLICIES / "archive").glob("*.pt"))
    assert sorted(m.name for m in models() if not m.archived) == committed
    assert sorted(m.name for m in models() if m.archived) == archived
    needed = {m.over for m in models() if m.recommended and m.over}
    assert all(m.recommended or m.name in needed for m in models() if not m.archived)  # what is shipped
    tracked = subprocess.run(["git", "ls-files", "policies"], cwd=POLICIES.parent, capture_output=True, text=True)
    assert ".run/" not in tracked.stdout, "a run's resumable state is the user's, not the repository's"
    for m in models():
        folder = POLICIES / ("archive" if m.archived else "")
        assert m.checkpoint == folder / f"{m.name}.pt"
        ck = torch.load(m.checkpoint, map_location="cpu", weights_only=True)
        card = json.loads((folder / f"{m.name}.metrics.json").read_text())["test"]
        if "format" in ck:  # a PPO policy
            assert m.role == ("gap_policy" if ck["kind"] == "gap_policy" else "selector"), m.name
            assert {s: pytest.approx(v["success_rate"], abs=5e-5) for s, v in card.items()} == m.figures, m.name
            assert Path(ck["train"].get("gap_policy") or "").stem == m.over, m.name
        else:  # offline: the regressor or the supervised selector
            assert m.role == ("aux" if ck["train"]["mode"] == "aux" else "selector"), m.name
            for s, v in card.items():
                assert m.figures[s]["tau_accuracy"] == pytest.approx(v["tau_accuracy"], abs=5e-5), m.name
                assert m.figures[s]["width_error_cm"] == pytest.approx(v["width_error_cm"], abs=5e-4), m.name
        assert m.grid_source == ck["train"]["grid_source"], m.name
        if "format" in ck:  # the chain the tree still holds ends the lineage (a dropped ancestor's TOML is gone)
            chain = _chain(m.name, ck)
            assert bool(m.lineage) == bool(chain) and list(m.lineage)[len(m.lineage) - len(chain):] == chain, m.name
        assert m.card is not None and m.summary


def test_one_recommended_model_per_role_and_grid_source_and_each_is_shipped():
    pyproject = tomllib.loads((POLICIES.parent / "pyproject.toml").read_text())
    shipped = pyproject["tool"]["setuptools"]["package-data"]["gapperc.models"]
    for role in ROLES:
        for src in SOURCES:
            found = [m for m in models() if m.role == role and m.grid_source == src and m.recommended]
            assert len(found) == 1, (role, src, found)
            assert f"{found[0].name}.*" in shipped
    assert sum(m.recommended for m in models()) == len(ROLES) * len(SOURCES)


def test_names_resolve_to_checkpoints_and_defaults_are_the_recommended_ones(tmp_path):
    from gapperc.evaluate.trials import EvalConfig

    lidar = recommended("gap_policy", "lidar")
    assert resolve("lidar", "gap_policy") == resolve(lidar.name, "gap_policy") == str(lidar.checkpoint)
    assert resolve(None, "selector", "gt") == str(recommended("selector", "gt").checkpoint)
    assert resolve(str(tmp_path / "mine.pt"), "gap_policy") == str(tmp_path / "mine.pt")  # a file is a file
    cfg = EvalConfig(grid_source="gt")
    assert Path(cfg.gap_policy_path).stem == recommended("gap_policy", "gt").name
    assert Path(cfg.selector_path).stem == recommended("selector", "gt").name
    with pytest.raises(ConfigError, match="is a selector, not a gap_policy"):
        resolve("selector_lidar", "gap_policy")
    with pytest.raises(ConfigError, match=r"nor a model in the registry; known: .* \(the recommended gap_policy\)"):
        resolve("no_such_model", "gap_policy")
    with pytest.raises(ConfigError, match="neither a checkpoint file nor a model") as err:  # any role: names only
        resolve("no_such_model", None)
    assert "recommended" not in str(err.value)


def test_models_lists_the_registry_and_shows_a_card():
    r = cli("models")
    assert r.returncode == 0
    for m in models():
        assert any(line.split()[:2] in ([m.name, m.grid_source], ["*", m.name]) for line in r.stdout.splitlines())
    best = recommended("gap_policy", "lidar")
    r = cli("models", "show", best.name)
    assert r.returncode == 0 and "(recommended)" in r.stdout
    assert best.card.read_text() in r.stdout and " -> ".join([*best.lineage, best.name]) in r.stdout
    refused(cli("models", "show", "nope"), "no model 'nope'")
    refused(cli("evaluate-policy", "selector_lidar", "--gap-policy", "selector_rl", "--worlds", "smoke"),
            "is a selector, not a gap_policy")
    refused(cli("evaluate-policy", "lidar", "--worlds", "smoke"), "name a model")


def test_an_archived_selector_runs_over_its_gap_policy_where_that_was_archived_too():
    """selector_lidar recorded ``policies/gap_policy_lidar.pt``; both are in policies/archive/ now."""
    from gapperc.learn.registry import model, trained_over

    ck = torch.load(model("selector_lidar").checkpoint, map_location="cpu", weights_only=True)
    assert ck["train"]["gap_policy"] == "policies/gap_policy_lidar.pt" and not Path(ck["train"]["gap_policy"]).exists()
    assert trained_over(ck) == str(model("gap_policy_lidar").checkpoint)
    now = torch.load(recommended("selector", "lidar").checkpoint, map_location="cpu", weights_only=True)
    assert trained_over(now) == now["train"]["gap_policy"] == "policies/gap_policy_lidar_building.pt"
    r = cli("evaluate-policy", "selector_lidar", "--worlds", "smoke", "--episodes", "1", "--grid-source", "gt")
    assert r.returncode == 0, r.stderr
