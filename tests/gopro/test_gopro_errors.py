"""Bad inputs give a GoProError that names the file and the cause; bad payloads are skipped."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from umi_ops.gopro.mp4 import read_movie, telemetry_track
from umi_ops.gopro.reader import GoProError, read_gopro, read_gpmf_payloads


def _raises(reader, path: Path, cause: str) -> GoProError:
    with pytest.raises(GoProError, match=cause) as e:
        reader(path)
    assert str(path) in str(e.value)
    assert isinstance(e.value, ValueError)
    return e.value


def test_zero_byte_file(tmp_path: Path) -> None:
    p = tmp_path / "GX010002.MP4"
    p.touch()
    _raises(read_gopro, p, "empty file")
    raw = tmp_path / "empty.raw"
    raw.touch()
    _raises(read_gpmf_payloads, raw, "empty file")


def test_text_file_named_mp4(tmp_path: Path) -> None:
    p = tmp_path / "notes.MP4"
    p.write_text("These are my notes about the session, not a video.\n" * 3)
    _raises(read_gopro, p, "not an MP4")


def test_missing_file(tmp_path: Path) -> None:
    _raises(read_gopro, tmp_path / "nope.MP4", "file not found")


def test_truncated_mp4(written, tmp_path: Path) -> None:
    data = written.path.read_bytes()
    p = tmp_path / "cut.MP4"
    p.write_bytes(data[: len(data) // 2])
    _raises(read_gopro, p, "truncated")


def test_phone_style_mp4(tmp_path: Path, synth) -> None:
    w = synth.write(tmp_path / "IMG_0001.MP4", telemetry=False)
    _raises(read_gopro, w.path, "no GPMF telemetry track")


def test_garbage_payload_file(tmp_path: Path) -> None:
    p = tmp_path / "junk.gpmf"
    p.write_bytes(bytes(range(1, 200)))
    _raises(read_gpmf_payloads, p, "not GPMF data")


def test_corrupted_payload_in_the_middle_is_skipped(written, tmp_path: Path) -> None:
    m = read_movie(written.path)
    t = telemetry_track(m)
    assert t is not None
    data = bytearray(written.path.read_bytes())
    off = int(t.samples.offsets[1])
    data[off : off + 4] = b"\x01\x02\x03\x04"  # payload 1 no longer starts with a FourCC
    p = tmp_path / "bad_payload.MP4"
    p.write_bytes(bytes(data))
    g = read_gopro(p)
    assert any("payload 1" in w and "corrupted" in w for w in g.warnings)
    assert g.accl is not None and g.gyro is not None
    n_per = 1001 * 200 // 1000  # about 200 samples per payload
    assert len(written.accl) - len(g.accl) == pytest.approx(n_per, abs=2)
    # the surviving samples keep their times and values
    rel = g.accl.t_ns - g.start_t_ns
    idx = np.searchsorted(written.accl.t_ns, rel)
    assert np.abs(written.accl.t_ns[idx] - rel).max() <= 1_000
    assert np.abs(written.accl.xyz[idx] - g.accl.xyz).max() < 2e-3
    assert g.serial == "C3441325123456"


def test_every_payload_corrupted(written, tmp_path: Path) -> None:
    m = read_movie(written.path)
    t = telemetry_track(m)
    assert t is not None
    data = bytearray(written.path.read_bytes())
    for off in t.samples.offsets:
        data[int(off) : int(off) + 4] = b"\x00\x01\x02\x03"
    p = tmp_path / "all_bad.MP4"
    p.write_bytes(bytes(data))
    _raises(read_gopro, p, "every telemetry payload is corrupted")


def test_plain_remux_loses_serial_but_keeps_telemetry(written, tmp_path: Path) -> None:
    """ffmpeg keeps the gpmd track with -copy_unknown but drops moov/udta/GPMF and mvhd's date."""
    import shutil
    import subprocess

    if shutil.which("ffmpeg") is None:
        pytest.skip("ffmpeg is not installed")
    out = tmp_path / "remux.MP4"
    cmd = ["ffmpeg", "-v", "error", "-y", "-i", str(written.path), "-map", "0:0", "-map", "0:1", "-c", "copy"]
    subprocess.run([*cmd, "-copy_unknown", str(out)], check=True, capture_output=True, timeout=60)
    g = read_gopro(out)
    assert g.serial is None
    assert g.model == "HERO9 Black"  # from DVNM in the payloads
    assert g.accl is not None and len(g.accl) == len(written.accl)
    if g.creation_time_ns is None:
        assert g.start_t_ns is None and any("start time unknown" in w for w in g.warnings)
