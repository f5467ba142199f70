"""What a user waits for: ``python -m jaxcal.calibrate`` on one photo from a cold process and on
a folder of photos, with XLA's persistent compilation cache and without.

    python benchmarks/bench_calibrate.py [--repeats 7] [--photos 1000] [--folder-repeats 3]
                                         [--label NAME] [--quick]

Every figure is the wall time of fresh processes (``subprocess.run`` of ``sys.executable``, the
default method ``fused``, ``--quiet --json -``), repeated ``--repeats`` times (the folder
``--folder-repeats`` times: at about 0.4 s a photo on 2 cores, 1000 photos take minutes a run);
each is reported as its median and the mean with a 90 % Student-t interval over the n runs.
Contenders measured side by side run in rounds whose orders follow a Williams design
(``measure.williams_orders``), so that a change in the machine's load falls on all alike.

1. One photo, cold process, in three cache states (``JAXCAL_COMPILATION_CACHE``): *warm*, a
   temporary cache folder filled by one untimed run first; *off*, the variable empty; *cold*, a
   fresh empty folder each run (compiling and writing the cache).
2. Where a warm-cache cold process spends its time: ``python -c pass`` and ``python -c "import
   jaxcal.calibration.calibrate"`` as processes, and a child process (this script with ``--child``)
   that does what the command does and times each step with ``time.perf_counter``: importing
   ``jaxcal.calibration.calibrate``, enabling the cache (which imports jax), importing
   ``jaxcal.calibration.inference``, the first call of ``load_predictor()`` (the model file read,
   its programs read from the cache: :mod:`jaxcal.calibration.programs`), reading the photo, the
   first
   and the second prediction (``estimate_batch``, as the command calls it), and the plumb-line
   fusion (``fuse_with_lines``). The process's wall time beyond their sum is interpreter start,
   the child's own imports and exit.
3. A folder of ``--photos`` JPEGs (crops of one size at distinct offsets of the photo, so that
   the network compiles for one shape, as for photos from one camera) calibrated by one
   process: images/s of wall time, cache warm (filled by an untimed run on a few of them) and
   off.

The photo is a real photograph from the evaluation sets in ``~/.cache/jaxcal/eval`` where they
are present, else the shipped rendered frame ``jaxcal/assets/example_drive.jpg``, else a random
image; the record says which. The table goes to stdout and the raw record (every timing,
``measure.environment()`` and the check of the target, a warm-cache cold process in at most
3 s median) to ``benchmarks/results/calibrate/LABEL.json``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import measure

REPO = Path(__file__).resolve().parents[1]
EVAL = Path.home() / ".cache" / "jaxcal" / "eval"
SHIPPED_PHOTO = REPO / "jaxcal" / "assets" / "example_drive.jpg"
TARGET_S = 3.0
CACHE_VARIABLE = "JAXCAL_COMPILATION_CACHE"
# Crops of the folder's photos are this many pixels smaller than the photo on each axis; their
# offsets run over a CROP_MARGIN x CROP_MARGIN grid (distinct files for up to 1024 photos).
CROP_MARGIN = 32
# The folder's cache is warmed on this many of its photos: one batch of 8 and one single image.
WARMUP_PHOTOS = 9
CHILD_STEPS = (
    ("import_calibrate_s", "import jaxcal.calibration.calibrate"),
    ("enable_cache_s", "enable_compilation_cache() (imports jax)"),
    ("import_inference_s", "import jaxcal.calibration.inference"),
    ("load_predictor_s", "load_predictor() first call"),
    ("read_image_s", "read_image(photo)"),
    ("first_prediction_s", "first prediction"),
    ("second_prediction_s", "second prediction"),
    ("fusion_s", "fuse_with_lines (plumb lines)"),
)


# ---- statistics -----------------------------------------------------------------------------


def summary(values: list[float]) -> dict:
    """n, median, mean and the mean's 90 % t-interval (``None`` for fewer than two values)."""
    n, mean = len(values), statistics.fmean(values)
    half = None
    if n >= 2:
        half = measure.t_quantile_95(n - 1) * statistics.stdev(values) / math.sqrt(n)
    return {
        "n": n,
        "median": statistics.median(values),
        "mean": mean,
        "low": None if half is None else mean - half,
        "high": None if half is None else mean + half,
    }


def interval_text(s: dict, fmt: str = ".2f") -> str:
    low = "-" if s["low"] is None else format(s["low"], fmt)
    high = "-" if s["high"] is None else format(s["high"], fmt)
    return f"{format(s['median'], fmt):>8}  {format(s['mean'], fmt):>8} [{low}, {high}]"


def rounds(contenders: dict, repeats: int) -> tuple[dict, list]:
    """Each contender (a function returning one timing) called ``repeats`` times, in rounds
    ordered by a Williams design; returns the timings by name and the orders."""
    names = list(contenders)
    design = measure.williams_orders(len(names))
    times, orders = {name: [] for name in names}, []
    for r in range(repeats):
        order = [names[i] for i in design[r % len(design)]]
        orders.append(order)
        for name in order:
            times[name].append(contenders[name]())
    return times, orders


# ---- processes ------------------------------------------------------------------------------


def environment_with(cache: str | None) -> dict:
    """The environment with ``JAXCAL_COMPILATION_CACHE`` set to ``cache`` ("" turns it off)."""
    return {**os.environ, CACHE_VARIABLE: cache}


def timed_process(command: list[str], env: dict | None = None) -> tuple[float, str]:
    """Wall seconds and stdout of ``command``; ``SystemExit`` with its stderr if it fails."""
    start = time.perf_counter()
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed ({done.returncode}):\n{done.stderr}")
    return seconds, done.stdout


def calibrate(inputs: str, cache: str, expected: int) -> float:
    """Wall seconds of ``python -m jaxcal.calibrate INPUTS --quiet --json -``, checked to have
    calibrated ``expected`` images."""
    command = [sys.executable, "-m", "jaxcal.calibrate", inputs, "--quiet", "--json", "-"]
    seconds, stdout = timed_process(command, environment_with(cache))
    images = len(json.loads(stdout)["images"])
    if images != expected:
        raise SystemExit(f"calibrate {inputs}: {images} images calibrated, {expected} expected")
    return seconds


# ---- the photos -----------------------------------------------------------------------------


def find_photo() -> tuple[Path | None, str]:
    """A real photograph from the evaluation sets (a JPEG of ``places`` first), else the
    shipped rendered frame; ``(None, "generated")`` when neither is there."""
    for pattern in ("places/*.jpg", "**/*.jpg", "**/*.jpeg"):
        found = sorted(EVAL.glob(pattern)) if EVAL.is_dir() else []
        if found:
            return found[0], "eval photograph"
    if SHIPPED_PHOTO.is_file():
        return SHIPPED_PHOTO, "shipped rendered frame"
    return None, "generated"


def photo_image(path: Path | None):
    """The photo as a BGR array (``cv2.imread``), or for ``None`` smooth random structure with
    noise at 1067x1600."""
    import cv2
    import numpy as np

    if path is not None:
        return cv2.imread(str(path), cv2.IMREAD_COLOR)
    rng = np.random.default_rng(0)
    coarse = rng.uniform(0, 255, (1067 // 16 + 1, 1600 // 16 + 1, 3)).astype(np.float32)
    smooth = cv2.resize(coarse, (1600, 1067), interpolation=cv2.INTER_CUBIC)
    return np.clip(smooth + rng.normal(0.0, 6.0, smooth.shape), 0, 255).astype(np.uint8)


def write_photos(image, folder: Path, count: int) -> tuple[int, int]:
    """``count`` JPEGs in ``folder``: crops of ``image`` of one size at distinct offsets.
    Returns the crops' ``(height, width)``."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    height, width = image.shape[0] - CROP_MARGIN, image.shape[1] - CROP_MARGIN
    for i in range(count):
        y, x = (i // CROP_MARGIN) % CROP_MARGIN, i % CROP_MARGIN
        cv2.imwrite(str(folder / f"{i:05d}.jpg"), image[y : y + height, x : x + width])
    return height, width


# ---- the child process ----------------------------------------------------------------------


def child(photo: str) -> None:
    """What ``python -m jaxcal.calibrate PHOTO`` does for one photo, each step timed; prints
    one JSON object of the steps' seconds (``CHILD_STEPS``)."""
    from jaxcal import allocator

    allocator.tune()
    times, clock = {}, [time.perf_counter()]

    def lap(name):
        now = time.perf_counter()
        times[name], clock[0] = now - clock[0], now

    import jaxcal.calibration.calibrate as cli

    lap("import_calibrate_s")
    cli.enable_compilation_cache()
    lap("enable_cache_s")
    import numpy as np

    from jaxcal.calibration import fusion, inference, pipeline
    from jaxcal.calibration.inputs import read_image

    lap("import_inference_s")
    predictor = inference.load_predictor()
    lap("load_predictor_s")
    image = read_image(Path(photo))
    lap("read_image_s")
    for step in ("first_prediction_s", "second_prediction_s"):
        camera, _ = pipeline.estimate_batch(predictor, [image])
        values = [float(np.asarray(getattr(camera, n))[0]) for n in ("f", "cx", "cy", "lam")]
        lap(step)
    fusion.fuse_with_lines(image, *values)
    lap("fusion_s")
    print(json.dumps(times))


def child_process(photo: Path, cache: str) -> tuple[float, dict]:
    """Wall seconds of the ``--child`` process and its steps' seconds."""
    command = [sys.executable, str(Path(__file__).resolve()), "--child", str(photo)]
    seconds, stdout = timed_process(command, environment_with(cache))
    return seconds, json.loads(stdout.strip().splitlines()[-1])


# ---- the measurements -----------------------------------------------------------------------


def one_photo(photo: Path, scratch: Path, warm_cache: str, repeats: int) -> dict:
    """Part 1: the cold process on one photo, cache warm, off and cold."""
    calibrate(str(photo), warm_cache, 1)  # fills the warm cache (and the page cache)
    fresh = iter(range(repeats))

    def cold():
        return calibrate(str(photo), str(scratch / f"cold-{next(fresh)}"), 1)

    times, orders = rounds(
        {
            "warm": lambda: calibrate(str(photo), warm_cache, 1),
            "off": lambda: calibrate(str(photo), "", 1),
            "cold": cold,
        },
        repeats,
    )
    return {"seconds": times, "orders": orders}


def split(photo: Path, warm_cache: str, repeats: int) -> dict:
    """Part 2: where a warm-cache cold process spends its time."""
    steps = {name: [] for name, _ in CHILD_STEPS}

    def in_child():
        seconds, laps = child_process(photo, warm_cache)
        for name in steps:
            steps[name].append(laps[name])
        return seconds

    times, orders = rounds(
        {
            "python_pass": lambda: timed_process([sys.executable, "-c", "pass"])[0],
            "import_calibrate": lambda: timed_process(
                [sys.executable, "-c", "import jaxcal.calibration.calibrate"]
            )[0],
            "child": in_child,
        },
        repeats,
    )
    return {"process_seconds": times, "child_steps": steps, "orders": orders}


def folder(image, scratch: Path, count: int, repeats: int) -> dict:
    """Part 3: a folder of ``count`` photos in one process, cache warm and off."""
    photos, warmup = scratch / "photos", scratch / "warmup"
    hw = write_photos(image, photos, count)
    write_photos(image, warmup, min(count, WARMUP_PHOTOS))
    cache = str(scratch / "folder-cache")
    calibrate(str(warmup), cache, min(count, WARMUP_PHOTOS))
    times, orders = rounds(
        {
            "warm": lambda: calibrate(str(photos), cache, count),
            "off": lambda: calibrate(str(photos), "", count),
        },
        repeats,
    )
    rates = {name: [count / s for s in values] for name, values in times.items()}
    return {
        "photos": count,
        "hw": hw,
        "seconds": times,
        "images_per_second": rates,
        "orders": orders,
    }


# ---- the report -----------------------------------------------------------------------------


def summarize(record: dict) -> dict:
    """Median, mean and interval of every series of ``record``, by part and name."""
    one, parts, many = record["one_photo"], record["split"], record["folder"]
    return {
        "one_photo_s": {name: summary(v) for name, v in one["seconds"].items()},
        "process_s": {name: summary(v) for name, v in parts["process_seconds"].items()},
        "child_steps_s": {name: summary(v) for name, v in parts["child_steps"].items()},
        "folder_images_per_second": {
            name: summary(v) for name, v in many["images_per_second"].items()
        },
    }


def table(record: dict) -> str:
    photo, sums, env = record["photo"], record["summary"], record["environment"]
    n = record["options"]["repeats"]
    head = f"{'':44}{'median':>8}  {'mean':>8} [90 % interval]"
    lines = [
        f"photo: {photo['name']} ({photo['hw'][1]}x{photo['hw'][0]}, {photo['source']}); "
        f"{env['cpus']} cores, load {env['load_average'][0]:.1f} at the start, "
        f"{record['load_average_end'][0]:.1f} at the end",
        "",
        f"python -m jaxcal.calibrate PHOTO, cold process, seconds (n={n})",
        head,
    ]
    for name, words in (("warm", "cache warm"), ("off", "cache off"), ("cold", "cache cold")):
        lines.append(f"{words:44}{interval_text(sums['one_photo_s'][name])}")
    lines += ["", f"a cold process with the cache warm, seconds (n={n})", head]
    processes = (
        ("python_pass", "python -c pass"),
        ("import_calibrate", "python -c 'import jaxcal.calibration.calibrate'"),
    )
    for name, words in processes:
        lines.append(f"{words:44}{interval_text(sums['process_s'][name])}")
    lines.append("child process, in process:")
    for name, words in CHILD_STEPS:
        lines.append(f"  {words:42}{interval_text(sums['child_steps_s'][name])}")
    lines.append(f"{'child process wall':44}{interval_text(sums['process_s']['child'])}")
    many = record["folder"]
    lines += [
        "",
        f"python -m jaxcal.calibrate FOLDER, {many['photos']} photos of "
        f"{many['hw'][1]}x{many['hw'][0]}, images/s (n={record['options']['folder_repeats']})",
        head,
    ]
    for name, words in (("warm", "cache warm"), ("off", "cache off")):
        lines.append(f"{words:44}{interval_text(sums['folder_images_per_second'][name])}")
    target = record["target"]
    verdict = "met" if target["met"] else "NOT met"
    lines += [
        "",
        f"target: cold process, cache warm, median {target['cold_warm_cache_median_s']:.2f} s "
        f"<= {target['limit_s']:.1f} s: {verdict}",
    ]
    return "\n".join(lines)


def run(args) -> dict:
    environment = measure.environment()
    path, source = find_photo()
    image = photo_image(path)
    with tempfile.TemporaryDirectory(prefix="bench_calibrate-") as directory:
        scratch = Path(directory)
        if path is None:
            import cv2

            path = scratch / "photo.jpg"
            cv2.imwrite(str(path), image)
        warm_cache = str(scratch / "warm-cache")
        print(f"one photo, {args.repeats} x 3 processes ...", file=sys.stderr)
        one = one_photo(path, scratch, warm_cache, args.repeats)
        print(f"split, {args.repeats} x 3 processes ...", file=sys.stderr)
        parts = split(path, warm_cache, args.repeats)
        print(f"folder of {args.photos}, {args.folder_repeats} x 2 processes ...", file=sys.stderr)
        many = folder(image, scratch, args.photos, args.folder_repeats)
    record = {
        "environment": environment,
        "load_average_end": os.getloadavg(),
        "options": {
            "repeats": args.repeats,
            "photos": args.photos,
            "folder_repeats": args.folder_repeats,
            "quick": args.quick,
        },
        # The home folder as ~: a record names no machine's paths.
        "photo": {
            "name": path.name,
            "path": str(path).replace(str(Path.home()), "~", 1),
            "source": source,
            "hw": image.shape[:2],
        },
        "one_photo": one,
        "split": parts,
        "folder": many,
    }
    record["summary"] = summarize(record)
    median = record["summary"]["one_photo_s"]["warm"]["median"]
    record["target"] = {
        "cold_warm_cache_median_s": median,
        "limit_s": TARGET_S,
        "met": median <= TARGET_S,
    }
    return record


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="runs of each (default 7)")
    parser.add_argument("--photos", type=int, default=1000, help="photos in the folder")
    parser.add_argument(
        "--folder-repeats", type=int, default=3, help="runs on the folder, each state (default 3)"
    )
    parser.add_argument("--label", help="the record's name (default: today's date)")
    parser.add_argument("--quick", action="store_true", help="a smoke run: 2 repeats, 20 photos")
    parser.add_argument("--child", metavar="PHOTO", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        return child(args.child)
    if args.quick:
        args.repeats, args.photos, args.folder_repeats = 2, 20, 2
    if min(args.repeats, args.folder_repeats) < 2 or args.photos < 1:
        parser.error("--repeats and --folder-repeats need at least 2 (an interval), --photos 1")
    label = args.label or datetime.date.today().isoformat()
    record = run(args)
    print(table(record))
    print(f"record: {measure.write_record('calibrate', label, record)}")


if __name__ == "__main__":
    main()
