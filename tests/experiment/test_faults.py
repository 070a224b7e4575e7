"""Faults a long benchmark meets on disk and from the system: damaged checkpoints and cells,
results of another matrix in the same directory, SIGTERM."""

from __future__ import annotations

from pathlib import Path

import pytest

from forgetting_bench.experiment.checkpoints import COMPLETE, Checkpoints


def _write(checkpoints: Checkpoints, step: int) -> None:
    with checkpoints.write(step) as directory:
        (directory / "model.zip").write_bytes(bytes(range(256)) * (step + 1))
        (directory / "replay_buffer.pkl").write_bytes(b"buffer %d" % step)


def test_the_two_newest_whole_checkpoints_are_kept(tmp_path: Path) -> None:
    checkpoints = Checkpoints(tmp_path / "checkpoints")
    (tmp_path / "checkpoints" / "7").mkdir(parents=True)  # half-written when a run was killed
    for step in (1, 2, 3):
        _write(checkpoints, step)
    assert sorted(p.name for p in checkpoints.root.iterdir()) == ["2", "3"]
    assert checkpoints.latest() == (3, checkpoints.root / "3")


@pytest.mark.parametrize("damage", ["truncate", "delete", "alter"])
def test_a_damaged_newest_checkpoint_falls_back_to_the_one_before(
    tmp_path: Path, damage: str
) -> None:
    checkpoints = Checkpoints(tmp_path / "checkpoints")
    for step in (100, 200):
        _write(checkpoints, step)
    model = checkpoints.root / "200" / "model.zip"
    if damage == "truncate":
        model.write_bytes(model.read_bytes()[:100])
    elif damage == "delete":
        model.unlink()
    else:
        model.write_bytes(model.read_bytes()[::-1])
    assert checkpoints.latest() == (100, checkpoints.root / "100")
    assert (checkpoints.root / "200").is_dir()  # skipped, not removed, until asked

    (line,) = checkpoints.discard_damaged()
    assert str(checkpoints.root / "200") in line and "model.zip" in line and "removed" in line
    assert {"truncate": "bytes", "delete": "missing", "alter": "checksum"}[damage] in line
    assert sorted(p.name for p in checkpoints.root.iterdir()) == ["100"]
    assert checkpoints.discard_damaged() == []

    _write(checkpoints, 200)  # the run goes on from 100 and checkpoints again
    assert sorted(p.name for p in checkpoints.root.iterdir()) == ["100", "200"]


def test_a_checkpoint_that_fails_to_load_is_discarded(tmp_path: Path) -> None:
    checkpoints = Checkpoints(tmp_path / "checkpoints")
    for step in (100, 200):
        _write(checkpoints, step)
    checkpoints.discard(200)
    assert checkpoints.latest() == (100, checkpoints.root / "100")
    checkpoints.discard(100)
    assert checkpoints.latest() is None


def test_a_checkpoint_without_a_manifest_does_not_count(tmp_path: Path) -> None:
    checkpoints = Checkpoints(tmp_path / "checkpoints")
    _write(checkpoints, 100)
    (checkpoints.root / "100" / COMPLETE).write_text('{"written_at": "then"}')  # older version
    assert checkpoints.latest() is None
    (line,) = checkpoints.discard_damaged()
    assert "lists no files" in line and not checkpoints.root.joinpath("100").exists()
