"""Train a chain of recipes end to end, each stage starting from the one before.

A chain file (JSON) lists its stages in order: ``{"stages": [{"recipe": FILE, "workdir": DIR,
...}, ...]}``, recipe paths relative to the chain file. Each stage's recipe names the previous
stage's workdir as its ``init`` (the first none, or a file of its own); a stage whose workdir
holds a finished run is left as it is, an interrupted one resumes. The last stage's model is
exported to ``--export``.

    python -m experiments.recipes.chain experiments/recipes/shipped/chain.json --export OUT
    python -m experiments.recipes.chain experiments/recipes/shipped/chain.json --dry-run

``experiments/recipes/shipped/`` is the shipped model's chain: nine stages, each recipe the full
training config stored in that stage's shipped model file (``from``: the file and commit it was
read from; ``steps``: the steps it trained).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def read_chain(path) -> list[dict]:
    """The stages of a chain file, each with its recipe's path resolved and its config read;
    ``ValueError`` naming the file where a stage's ``init`` is not the stage before's workdir."""
    from jaxcal.training.train import read_recipe

    path = Path(path)
    try:
        stages = json.loads(path.read_text())["stages"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: not a chain file ({error})") from None
    out = []
    for i, stage in enumerate(stages):
        recipe = path.parent / stage["recipe"]
        config = read_recipe(recipe)
        if i > 0 and config.init != f"jaxcal:{stages[i - 1]['workdir']}":
            raise ValueError(
                f"{recipe}: init {config.init!r} is not the stage before's workdir "
                f"{stages[i - 1]['workdir']!r}"
            )
        out.append({**stage, "recipe": recipe, "config": config})
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("chain", help="a chain file")
    parser.add_argument("--export", help="write the last stage's model to this .safetensors file")
    parser.add_argument("--dry-run", action="store_true", help="check and list the stages only")
    args = parser.parse_args(argv)
    try:
        stages = read_chain(args.chain)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    for i, stage in enumerate(stages, 1):
        config = stage["config"]
        print(f"{i}/{len(stages)} {stage['recipe'].name}: {stage.get('what', '')} "
              f"(init {config.init}) -> {stage['workdir']}")  # fmt: skip
    if args.dry_run:
        return 0
    from jaxcal.nn import checkpoints
    from jaxcal.training import train

    for stage in stages:
        workdir = Path(stage["workdir"])
        # A finished stage answers at once that it is complete; an interrupted one resumes.
        resume = ["--resume"] if (workdir / "config.json").exists() else []
        code = train.main(["--recipe", str(stage["recipe"]), "--workdir", str(workdir), *resume])
        if code != 0:
            return code
    if args.export:
        return checkpoints.main(["export", stages[-1]["workdir"], args.export])
    return 0


if __name__ == "__main__":
    sys.exit(main())
