"""Builds the real-image pool from ``manifest.json``.

``python -m experiments.panoramas.build --sources DIR --out POOL`` reads each entry's source file
``DIR/<channel>/<name with / as +>@<version>/<path>``, checks its sha256, and writes:

- panoramas as 8-bit sRGB PNG ``POOL/panoramas/<split>/<id>.png`` (HDR and EXR tone-mapped:
  exposure putting the median luminance at 0.2, Reinhard ``x / (1 + x)``, sRGB curve; a cube map
  resampled to an equirect);
- photos byte for byte as ``POOL/photos/<split>/<scene>/<file>.jpg`` with a ``calibration.json``
  (jaxcal JSON, :mod:`jaxcal.data.folder`) per ``<split>/<scene>`` folder;
- ``POOL/pool.json``: the manifest's entries with their output paths.

``python -m experiments.panoramas.build --gather-from-mirrors --sources DIR`` fills ``DIR``:
GitHub files with ``git show`` from ``--mirrors/<owner>+<repo>/repo`` snapshots, Debian files
from ``apt-get download NAME=VERSION`` and ``dpkg-deb -x``.

EXR files need the ``openexr`` PyPI package where OpenCV is built without OpenEXR.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
import cv2  # noqa: E402
import numpy as np  # noqa: E402

MANIFEST = Path(__file__).with_name("manifest.json")
CUBE_FACES = ("posx", "negx", "posy", "negy", "posz", "negz")


def source_files(entry: dict) -> list[tuple[str, str]]:
    """``[(path inside the source, sha256)]`` of an entry: one file, or a cube map's six faces."""
    if "faces" in entry:
        return [(entry["faces"][f]["path"], entry["faces"][f]["sha256"]) for f in CUBE_FACES]
    return [(entry["source"]["path"], entry["sha256"])]


def source_root(sources: Path, entry: dict) -> Path:
    """The folder of an entry's source: ``DIR/<channel>/<name with / as +>@<version>``."""
    s = entry["source"]
    return sources / s["channel"] / f"{s['name'].replace('/', '+')}@{s['version']}"


def read_verified(sources: Path, entry: dict) -> list[bytes]:
    """The bytes of an entry's source files, each checked against its sha256."""
    out = []
    for path, sha in source_files(entry):
        file = source_root(sources, entry) / path
        if not file.is_file():
            sys.exit(f"error: {file}: missing (source of {entry['id']})")
        data = file.read_bytes()
        if hashlib.sha256(data).hexdigest() != sha:
            sys.exit(f"error: {file}: sha256 differs from the manifest (source of {entry['id']})")
        out.append(data)
    return out


def decode(data: bytes, fmt: str) -> np.ndarray:
    """An image ``(H, W, 3)`` BGR: ``uint8`` for JPEG, linear ``float32`` for HDR and EXR."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None and fmt == "exr":
        import OpenEXR

        with tempfile.NamedTemporaryFile(suffix=".exr") as tmp:
            tmp.write(data)
            tmp.flush()
            channels = OpenEXR.File(tmp.name).parts[0].channels
            rgb = (
                channels["RGB"].pixels
                if "RGB" in channels
                else np.dstack([channels[c].pixels for c in "RGB"])
            )
        image = np.ascontiguousarray(rgb[..., ::-1], dtype=np.float32)
    if image is None:
        raise ValueError(f"cannot decode a {fmt} image")
    return image[..., :3]


def tone_map(linear: np.ndarray) -> np.ndarray:
    """``uint8`` sRGB of linear BGR: median luminance to 0.2, Reinhard, sRGB curve."""
    x = np.maximum(np.nan_to_num(linear.astype(np.float64)), 0.0)
    luminance = x @ np.array([0.0722, 0.7152, 0.2126])
    x *= 0.2 / max(float(np.median(luminance)), 1e-8)
    x = x / (1.0 + x)
    x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)


def cube_to_equirect(faces: dict[str, np.ndarray], height: int) -> np.ndarray:
    """An equirect ``(height, 2 height, 3)`` of a cube map in the D3D / OpenGL face convention
    (left-handed, y up, z forward at the panorama's centre, longitude increasing to the right)."""
    width = 2 * height
    lon = (np.arange(width) + 0.5) / width * 2 * np.pi - np.pi
    lat = np.pi / 2 - (np.arange(height) + 0.5) / height * np.pi
    lon, lat = np.meshgrid(lon, lat)
    x, y, z = np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    on_x, on_y = (ax >= ay) & (ax >= az), (ay > ax) & (ay >= az)
    on_z = ~on_x & ~on_y
    rules = {  # face: (pixels on it, s, t, major axis)
        "posx": (on_x & (x > 0), -z, -y, ax),
        "negx": (on_x & (x <= 0), z, -y, ax),
        "posy": (on_y & (y > 0), x, z, ay),
        "negy": (on_y & (y <= 0), x, -z, ay),
        "posz": (on_z & (z > 0), x, -y, az),
        "negz": (on_z & (z <= 0), -x, -y, az),
    }
    out = np.zeros((height, width, 3), np.uint8)
    for name, (mask, s, t, major) in rules.items():
        face = faces[name]
        n = face.shape[0]
        u = ((s / major + 1) / 2 * n - 0.5).astype(np.float32)
        v = ((t / major + 1) / 2 * n - 0.5).astype(np.float32)
        warped = cv2.remap(face, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out[mask] = warped[mask]
    return out


def panorama(entry: dict, data: list[bytes]) -> np.ndarray:
    """The 8-bit sRGB BGR equirect of a panorama entry."""
    if "faces" in entry:
        faces = {f: decode(d, "jpg") for f, d in zip(CUBE_FACES, data, strict=True)}
        return cube_to_equirect(faces, entry["height"])
    image = decode(data[0], entry["format"])
    return image if image.dtype == np.uint8 else tone_map(image)


def photo_name(entry: dict) -> str:
    """An entry's file name in its scene folder: ``<benchmark subset>_<file name>``."""
    parts = Path(entry["source"]["path"]).parts
    return f"{parts[-3]}_{parts[-1]}"


def calibration_json(entries: list[dict]) -> dict:
    """The jaxcal JSON calibration of one folder of photos (``f = f_px / W`` with ``f_px`` the
    mean of ``fx, fy``; ``cx = cx_px / W``, ``cy = cy_px / H``, pixel centres at integers)."""
    images = []
    for e in entries:
        K = e["K"]
        w, h = e["width"], e["height"]
        images.append(
            {
                "path": photo_name(e),
                "width": w,
                "height": h,
                "f": 0.5 * (K[0][0] + K[1][1]) / w,
                "cx": K[0][2] / w,
                "cy": K[1][2] / h,
                "lam": 0.0,
                "K": K,
            }
        )
    first = dict(images[0])
    aggregate = {k: first[k] for k in ("f", "cx", "cy", "lam", "K")}
    return {"version": 1, "images": images, "aggregate": aggregate}


def write_if_changed(path: Path, data: bytes) -> None:
    """Writes ``data`` to ``path`` unless it already holds exactly that."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.is_file() or path.read_bytes() != data:
        path.write_bytes(data)


def build(sources: Path, out: Path, manifest: Path = MANIFEST) -> list[dict]:
    """Writes the pool under ``out``; returns its entries with their ``"output"`` paths."""
    doc = json.loads(manifest.read_text())
    entries = doc["entries"]
    for e in entries:  # every source checked before anything is written
        read_verified(sources, e)
    pool, folders = [], {}
    for e in entries:
        data = read_verified(sources, e)
        if e["kind"] == "panorama":
            rel = Path("panoramas") / e["split"] / f"{e['id']}.png"
            image = panorama(e, data)
            assert image.shape[:2] == (e["height"], e["width"]), e["id"]
            ok, png = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 6])
            write_if_changed(out / rel, png.tobytes())
        else:
            folder = Path("photos") / e["split"] / e["scene"]
            rel = folder / photo_name(e)
            write_if_changed(out / rel, data[0])
            folders.setdefault(folder, []).append(e)
        pool.append({**e, "output": rel.as_posix()})
        print(f"{rel}", flush=True)
    for folder, members in folders.items():
        text = json.dumps(calibration_json(members), indent=1) + "\n"
        write_if_changed(out / folder / "calibration.json", text.encode())
    meta = {k: v for k, v in doc.items() if k != "entries"}
    text = json.dumps({**meta, "entries": pool}, indent=1, ensure_ascii=False) + "\n"
    write_if_changed(out / "pool.json", text.encode())
    return pool


def gather(sources: Path, mirrors: Path, manifest: Path = MANIFEST) -> None:
    """Fills ``sources`` from git snapshots under ``mirrors`` and from Debian packages."""
    entries = json.loads(manifest.read_text())["entries"]
    debs: dict[tuple[str, str], Path] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for e in entries:
            s = e["source"]
            for path, sha in source_files(e):
                file = source_root(sources, e) / path
                if file.is_file() and hashlib.sha256(file.read_bytes()).hexdigest() == sha:
                    continue
                if s["channel"] == "github":
                    repo = mirrors / s["name"].replace("/", "+") / "repo"
                    git = ["git", "-C", str(repo), "show", f"{s['version']}:{path}"]
                    data = subprocess.run(git, capture_output=True, check=True).stdout
                elif s["channel"] == "debian":
                    key = (s["name"], s["version"])
                    if key not in debs:
                        d = Path(tmp) / f"{s['name']}@{s['version']}"
                        d.mkdir()
                        subprocess.run(
                            ["apt-get", "download", f"{s['name']}={s['version']}"],
                            cwd=d,
                            check=True,
                            capture_output=True,
                        )
                        deb = next(d.glob("*.deb"))
                        subprocess.run(["dpkg-deb", "-x", str(deb), str(d / "x")], check=True)
                        debs[key] = d / "x"
                    data = (debs[key] / path).read_bytes()
                else:
                    sys.exit(f"error: {e['id']}: no gatherer for channel {s['channel']}")
                file.parent.mkdir(parents=True, exist_ok=True)
                file.write_bytes(data)
                print(file, flush=True)


def main(argv: list[str] | None = None) -> None:
    """Command line: build the pool, or gather its sources."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sources", type=Path, required=True, help="raw source files")
    p.add_argument("--out", type=Path, help="pool folder to write")
    p.add_argument("--gather-from-mirrors", action="store_true", help="fill --sources, then stop")
    p.add_argument(
        "--mirrors",
        type=Path,
        help="folder of git clones, one per repository, as <owner>+<repo>/repo (bare or not)",
    )
    p.add_argument("--manifest", type=Path, default=MANIFEST)
    a = p.parse_args(argv)
    if a.gather_from_mirrors:
        if a.mirrors is None:
            p.error("--gather-from-mirrors needs --mirrors DIR")
        gather(a.sources, a.mirrors, a.manifest)
        return
    if a.out is None:
        p.error("--out is required unless --gather-from-mirrors")
    pool = build(a.sources, a.out, a.manifest)
    print(f"{len(pool)} files written under {a.out}")


if __name__ == "__main__":
    main()
