"""``python -m experiments.calibration.fusion``: the spreads that weigh the network's ``lam``
against one view's plumb lines (:mod:`jaxcal.calibration.fusion`).

On synthetic views of the **validation** street scenes (never trained on, and apart from the
test split the fused method is judged on), made as the test set is (KITTI-like sources,
320 x 960, the paper's camera ranges): DeepSup's ``lam`` and the plumb lines' (centred on the
network's principal point, in units of its ``f``) against the truth, as ``|log(lam / lam_true)|``.

- the network's spread: the median over the views;
- the lines' spread as a function of ``n_curves``: the views binned by their number of straight
  curves (equal counts), the median in each bin (a pincushion or straight reading of a barrel
  view counts as infinitely wrong), made non-increasing in ``n_curves`` (:func:`spread_table`);
  :mod:`jaxcal.calibration.fusion` interpolates it between the bins' mean ``n_curves``.

Writes ``results.json`` and ``table.md`` to ``--out``; ``--write`` also stores both spreads in
the model file's metadata (``network_log_spread``, ``lines_log_spread``), where
:class:`jaxcal.calibration.inference.Predictor` reads them in place of the defaults of
:mod:`jaxcal.calibration.fusion`.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from experiments.calibration.report import compute_and_publish, experiment_parser

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "fusion"


def log_errors(predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``|log(predicted / truth)|`` per view; ``inf`` where the signs differ or one is zero."""
    predicted = np.asarray(predicted, np.float64)
    truth = np.asarray(truth, np.float64)
    same_sign = np.sign(predicted) * np.sign(truth) > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.abs(np.log(np.abs(predicted) / np.abs(truth)))
    return np.where(same_sign, ratio, np.inf)


# A bin whose median reading is of the wrong sign (mostly failures) gets this spread: the lines
# then weigh less than a thousandth.
FAILED_SPREAD = 10.0


def non_increasing(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The weighted least-squares non-increasing fit of ``values`` (pool adjacent violators)."""
    blocks = []  # [mean, weight, count]
    for value, weight in zip(np.asarray(values, float), np.asarray(weights, float), strict=True):
        blocks.append([value, weight, 1])
        while len(blocks) > 1 and blocks[-2][0] < blocks[-1][0]:
            (m1, w1, c1), (m2, w2, c2) = blocks[-2], blocks[-1]
            blocks[-2:] = [[(m1 * w1 + m2 * w2) / (w1 + w2), w1 + w2, c1 + c2]]
    return np.concatenate([np.full(count, mean) for mean, _, count in blocks])


def spread_table(n_curves: np.ndarray, errors: np.ndarray, bins: int) -> dict:
    """The lines' spread by ``n_curves``: per-view ``errors`` binned by ``n_curves`` (equal
    counts), each bin's median, made non-increasing in ``n_curves`` (more straight curves never
    make the lines worse; the fit pools neighbouring bins that say otherwise, which are noise)."""
    n_curves = np.asarray(n_curves, np.float64)
    order = np.argsort(n_curves, kind="stable")
    rows = []
    for part in np.array_split(order, bins):
        if len(part) == 0:
            continue
        median = float(np.median(errors[part]))
        rows.append(
            {
                "views": len(part),
                "n_curves_min": float(n_curves[part].min()),
                "n_curves_max": float(n_curves[part].max()),
                "n_curves_mean": float(n_curves[part].mean()),
                "median_log_error": median,
            }
        )
    if len(rows) < 2:
        raise ValueError(f"{len(n_curves)} views make {len(rows)} bins: need at least two")
    medians = np.array([min(r["median_log_error"], FAILED_SPREAD) for r in rows])
    fitted = non_increasing(medians, [r["views"] for r in rows])
    for row, spread in zip(rows, fitted, strict=True):
        row["spread"] = float(spread)
    return {"bins": rows, "table": [(r["n_curves_mean"], r["spread"]) for r in rows]}


def measure(predictor, test_set) -> dict:
    """Per-view network and lines ``lam`` on ``test_set`` and their log errors."""
    from experiments.calibration.networks import predict_parameters
    from jaxcal.calibration.fusion import fuse_with_lines

    predictions = predict_parameters(predictor, test_set.images)
    fused = [fuse_with_lines(test_set.images[i], *predictions[i]) for i in range(len(predictions))]
    lines_lam = np.array([np.nan if r["lines_lam"] is None else r["lines_lam"] for r in fused])
    truth = test_set.labels[:, 3]
    distorted = truth != 0
    return {
        "network_lam": predictions[distorted, 3],
        "lines_lam": lines_lam[distorted],
        "n_curves": np.array([r["n_curves"] for r in fused])[distorted],
        "true_lam": truth[distorted],
        "network_log_error": log_errors(predictions[distorted, 3], truth[distorted]),
        "lines_log_error": log_errors(np.nan_to_num(lines_lam[distorted]), truth[distorted]),
    }


def run(predictor, test_set, *, bins: int = 6) -> dict:
    views = measure(predictor, test_set)
    law = spread_table(views["n_curves"], views["lines_log_error"], bins)
    return {
        "test_set": {"name": test_set.name, **test_set.info, "views": len(views["true_lam"])},
        "network_spread": float(np.median(views["network_log_error"])),
        "lines_law": law,
        "lines_not_barrel": int(np.sum(~np.isfinite(views["lines_log_error"]))),
        "views": views,
    }


def write_spreads(model_file: str, results: dict) -> None:
    """Store the measured spreads in ``model_file``'s metadata (the weights are unchanged)."""
    from jaxcal.nn.checkpoints import with_measurements

    measured = {
        "network_log_spread": round(results["network_spread"], 3),
        "lines_log_spread": [[round(n, 1), round(s, 3)] for n, s in results["lines_law"]["table"]],
        "fusion_measured_on": results["test_set"]["name"],
    }
    with_measurements(model_file, model_file, measured)


def markdown(results: dict) -> str:
    law = results["lines_law"]
    lines = [
        f"Network: median |log(lam / lam_true)| {results['network_spread']:.3f} over "
        f"{results['test_set']['views']} views; lines: {results['lines_not_barrel']} readings "
        "not barrel (infinite error).",
        "",
        "| n_curves (mean) | views | lines median abs. log error | spread (non-increasing) |",
        "| --- | --- | --- | --- |",
    ]
    for row in law["bins"]:
        lines.append(
            f"| {row['n_curves_min']:.0f}-{row['n_curves_max']:.0f} "
            f"({row['n_curves_mean']:.1f}) | {row['views']} | "
            f"{row['median_log_error']:.3f} | {row['spread']:.3f} |"
        )
    table = ", ".join(f"({n:.1f}, {spread:.3f})" for n, spread in law["table"])
    lines += ["", f"jaxcal.calibration.fusion table: ({table})", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = experiment_parser(
        "python -m experiments.calibration.fusion",
        __doc__.splitlines()[0],
        out=DEFAULT_OUT,
        quick="16 small views (a smoke run)",
        kitti="unused",
    )
    parser.add_argument("--scenes", type=int, default=50, help="validation scenes (one view each)")
    parser.add_argument("--variants", type=int, default=4, help="cameras per view")
    parser.add_argument("--bins", type=int, default=6)
    parser.add_argument(
        "--write", action="store_true", help="store the spreads in the (.safetensors) model file"
    )
    args = parser.parse_args(argv)
    if args.write and not (args.checkpoint and args.checkpoint[0].endswith(".safetensors")):
        parser.error("--write needs --checkpoint MODEL.safetensors")
    import jaxcal
    from experiments.calibration import data
    from jaxcal.training.train import streets_cache_dir

    def compute() -> dict:
        hw = ((160, 480), (188, 621)) if args.quick else ((320, 960), (375, 1242))
        test_set = data.synthetic_test_set(
            n_scenes=4 if args.quick else args.scenes,
            views_per_scene=1,
            variants=4 if args.quick else args.variants,
            out_hw=hw[0],
            source_hw=hw[1],
            split="val",
            cache_dir=str(streets_cache_dir()),
        )
        predictor = jaxcal.load_predictor(*args.checkpoint[:1])
        results = run(predictor, test_set, bins=3 if args.quick else args.bins)
        if args.write:
            write_spreads(args.checkpoint[0], results)
        return results

    return compute_and_publish(args.out, parser.prog, argv, compute, markdown)


if __name__ == "__main__":
    sys.exit(main())
