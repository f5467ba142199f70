"""Faults while writing: a process killed mid-write, a training run killed mid-checkpoint, a full
disk. What is left is each file complete or absent, never half of one."""

import errno
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxcal import validation
from jaxcal.calibration import calibrate, inputs
from jaxcal.nn import checkpoints

POLL_TIMEOUT_S = 60

# Writes three undistorted-style frames as --undistort does (jaxcal.data.images.write_png), then
# stalls halfway through the fourth: the parent kills it there, mid-write by construction.
STALLED_WRITER = textwrap.dedent(
    """
    import os, sys, time
    import numpy as np
    from jaxcal.data.images import write_png

    real_fdopen = os.fdopen
    calls = []

    class HalfThenStall:
        def __init__(self, file):
            self.file = file
        def __enter__(self):
            return self
        def __exit__(self, *exc):
            return self.file.__exit__(*exc)
        def write(self, data):
            self.file.write(data[: len(data) // 2])
            self.file.flush()
            print("stalled", flush=True)
            time.sleep(600)
        def __getattr__(self, name):
            return getattr(self.file, name)

    def fdopen(fd, *args, **kwargs):
        calls.append(fd)
        file = real_fdopen(fd, *args, **kwargs)
        return HalfThenStall(file) if len(calls) == 4 else file

    os.fdopen = fdopen
    rng = np.random.default_rng(0)
    for i in range(5):
        write_png(os.path.join(sys.argv[1], f"frame_{i:06d}.png"),
                  rng.integers(0, 256, (60, 80, 3), dtype=np.uint8))
    """
)


def _wait_for_line(process, line: str) -> None:
    deadline = time.monotonic() + POLL_TIMEOUT_S
    while time.monotonic() < deadline:
        got = process.stdout.readline()
        if got.strip() == line:
            return
        if not got and process.poll() is not None:
            break
    process.kill()
    raise AssertionError(f"the writer never printed {line!r}: {process.stderr.read()[-2000:]}")


def _env():
    return dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(Path(__file__).parents[1]))


def test_killed_writer_leaves_complete_images_and_ignored_temporaries(tmp_path):
    out = tmp_path / "undistorted"
    out.mkdir()
    process = subprocess.Popen(
        [sys.executable, "-c", STALLED_WRITER, str(out)], env=_env(), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    _wait_for_line(process, "stalled")
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=10)
    names = sorted(p.name for p in out.iterdir())
    images = [n for n in names if n.endswith(".png")]
    assert images == [f"frame_{i:06d}.png" for i in range(3)], names
    for name in images:
        data = (out / name).read_bytes()
        assert validation.truncation_error(data) is None
        assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (60, 80, 3)
    # The half-written fourth frame stays under a hidden .tmp name that no reader takes.
    (leftover,) = set(names) - set(images)
    assert leftover.startswith(".frame_000003.png.") and leftover.endswith(".tmp")
    found = sorted(source.path.name for source in inputs.expand_inputs([str(out)]))
    assert found == images


# Saves a small state at steps 0, 1, 2, ... as training does (jaxcal.nn.checkpoints.save), forever.
SAVING_FOREVER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from jaxcal.nn import checkpoints

    manager = checkpoints.open_manager(sys.argv[1], max_to_keep=2)
    step = 0
    while True:
        state = {"params": {"w": np.full((256, 256), step, np.float32)}}
        checkpoints.save(manager, step, model_state=state, opt_state={"count": np.int32(step)},
                         loader_state={"step": step}, meta={"step": step})
        manager.wait_until_finished()
        print(step, flush=True)
        step += 1
    """
)


def _orbax_temporaries(directory: Path) -> list[Path]:
    return [p for p in directory.iterdir() if "tmp" in p.name]


def test_killed_checkpoint_save_leaves_the_latest_loadable(tmp_path):
    directory = tmp_path / "checkpoints"
    process = subprocess.Popen(
        [sys.executable, "-c", SAVING_FOREVER, str(directory)], env=_env(),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        _wait_for_line(process, "0")  # one complete save, then kill during a later one
        deadline = time.monotonic() + POLL_TIMEOUT_S
        while not _orbax_temporaries(directory) and time.monotonic() < deadline:
            time.sleep(0.001)
        mid_save = bool(_orbax_temporaries(directory))
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=10)
    assert mid_save, "no save in progress was seen"
    manager = checkpoints.open_manager(directory, create=False)
    step = checkpoints.latest_step(manager)
    assert step is not None and step >= 0
    target = {"params": {"w": np.zeros((256, 256), np.float32)}}
    restored = checkpoints.restore(manager, model_target=target, step=step)
    np.testing.assert_array_equal(np.asarray(restored["model"]["params"]["w"]), float(step))
    assert checkpoints.restore_meta(manager, step)["step"] == step


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from test_inference import write_tiny_checkpoint

    return str(write_tiny_checkpoint(tmp_path_factory.mktemp("model") / "tiny.safetensors"))


def _full_disk_fdopen(real_fdopen):
    """``os.fdopen`` whose files take half of a write and then report a full disk."""

    class Full:
        def __init__(self, file):
            self.file = file

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return self.file.__exit__(*exc)

        def write(self, data):
            self.file.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    return lambda fd, *args, **kwargs: Full(real_fdopen(fd, *args, **kwargs))


@pytest.mark.parametrize("flag,name", [("--json", "out.json"), ("--export", "cameras.txt")])
def test_full_disk_is_one_line_and_leaves_no_file(
    flag, name, tmp_path, monkeypatch, capsys, tiny_checkpoint
):
    image = tmp_path / "a.png"
    cv2.imwrite(str(image), np.random.default_rng(0).integers(0, 256, (96, 128, 3), np.uint8))
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("old")
    monkeypatch.setenv("JAXCAL_COMPILATION_CACHE", "")
    monkeypatch.setattr(os, "fdopen", _full_disk_fdopen(os.fdopen))
    code = calibrate.main([str(image), flag, str(out / name), "--checkpoint", tiny_checkpoint])
    err = capsys.readouterr().err.strip()
    assert code == 1
    assert len(err.splitlines()) == 1, err
    assert f"{out / name}: cannot write (No space left on device); nothing was written" in err
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
