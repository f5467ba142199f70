"""Training recipes as data: every recipe parses, and the shipped model's chain is whole and
ends in the config stored in the shipped model file."""

import dataclasses
import json
from pathlib import Path

import pytest

from experiments.recipes import chain
from jaxcal.calibration.inference import DEFAULT_CHECKPOINT
from jaxcal.nn import checkpoints
from jaxcal.training.configs import config_from_dict
from jaxcal.training.train import read_recipe

RECIPES = Path(__file__).resolve().parents[1] / "experiments" / "recipes"
SHIPPED_CHAIN = RECIPES / "shipped" / "chain.json"


@pytest.mark.parametrize("path", sorted(RECIPES.rglob("*.json")), ids=lambda p: p.name)
def test_every_recipe_parses(path):
    if path.name.endswith("chain.json"):  # a chain: its recipes read and its stages linked
        assert chain.read_chain(path)
        return
    assert read_recipe(path).preset in ("cpu", "paper", "smoke")


def test_the_shipped_chain_links_its_stages_and_ends_in_the_shipped_model():
    stages = chain.read_chain(SHIPPED_CHAIN)
    assert len(stages) == 9 and stages[0]["config"].init is None
    metadata, _ = checkpoints.read_model_file(DEFAULT_CHECKPOINT)
    shipped = config_from_dict(json.loads(metadata["config"]))
    last = stages[-1]["config"]
    assert dataclasses.replace(last, init=shipped.init) == shipped
    assert stages[-1]["steps"] == int(metadata["step"])


def test_a_broken_link_is_named(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"preset": "smoke"}))
    (tmp_path / "b.json").write_text(json.dumps({"preset": "smoke", "init": "jaxcal:runs/x"}))
    path = tmp_path / "chain.json"
    stages = [{"recipe": "a.json", "workdir": "runs/a"}, {"recipe": "b.json", "workdir": "runs/b"}]
    path.write_text(json.dumps({"stages": stages}))
    with pytest.raises(ValueError, match="b.json: init 'jaxcal:runs/x' is not the stage before"):
        chain.read_chain(path)


def test_the_dry_run_lists_every_stage(capsys):
    assert chain.main([str(SHIPPED_CHAIN), "--dry-run"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 9 and lines[-1].startswith("9/9 09-cpu25-mixed-full-seed1.json")
