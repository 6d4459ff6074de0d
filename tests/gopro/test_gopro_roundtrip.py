"""Write a synthetic HERO9-style MP4 and read it back (values, times, camera and video facts)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from umi_ops.gopro.klv import decode_strings, parse_klv
from umi_ops.gopro.mp4 import read_movie, read_timecode, telemetry_track
from umi_ops.gopro.reader import IMU_SCHEMA, GoProError, imu_table, read_gopro
from umi_ops.gopro.writer import HERO9_ACCL_SCAL, HERO9_GYRO_SCAL, ImuSeries, write_gopro_mp4


def test_camera_and_video_facts_round_trip(written, synth) -> None:
    g = read_gopro(written.path)
    assert g.serial == synth.serial
    assert g.model == "HERO9 Black"
    assert g.video is not None
    assert g.video.fps == synth.fps
    assert g.video.n_frames == synth.n_frames
    assert (g.video.width, g.video.height, g.video.codec) == (synth.width, synth.height, "h264")
    assert g.start_t_ns == synth.start_ns  # the start lies on a timecode frame boundary
    assert g.timecode == "18:56:53:12"
    assert g.duration_s == pytest.approx(synth.n_frames / float(synth.fps), abs=0.05)
    assert g.warnings == []


def test_imu_values_round_trip_within_scal_quantization(written) -> None:
    g = read_gopro(written.path)
    for stream, series, scal in (
        (g.accl, written.accl, HERO9_ACCL_SCAL),
        (g.gyro, written.gyro, HERO9_GYRO_SCAL),
    ):
        assert stream is not None
        assert len(stream) == len(series)
        assert stream.orin == "ZXY"
        assert stream.scal.tolist() == [scal] * 3
        err = np.abs(stream.xyz - series.xyz)
        assert err.max() <= 0.5 / scal + 1e-12
        assert err.max() > 0  # really quantized, not passed through as floats
        # stored order is (Z, X, Y) of the GoPro: camera (-y, -x, -z)
        assert stream.xyz_stored[:, 0] == pytest.approx(-stream.xyz[:, 1])
        assert stream.xyz_stored[:, 1] == pytest.approx(-stream.xyz[:, 0])
        assert stream.xyz_stored[:, 2] == pytest.approx(-stream.xyz[:, 2])


def test_imu_times_round_trip(written, synth) -> None:
    g = read_gopro(written.path)
    assert g.accl is not None and g.gyro is not None
    for stream, series in ((g.accl, written.accl), (g.gyro, written.gyro)):
        rel = stream.t_ns - synth.start_ns
        assert np.abs(rel - series.t_ns).max() <= 1_000  # STMP has microsecond resolution
        assert stream.rate_hz == pytest.approx(200.0, rel=1e-3)
        assert stream.t_ns.dtype == np.int64


def test_offset_and_jittered_imu_times_within_a_sample_period(tmp_path: Path, synth) -> None:
    w = synth.write(tmp_path / "j.MP4", t0_ns=-3_100_000, jitter_ns=300_000)  # starts before frame 0
    g = read_gopro(w.path)
    assert g.gyro is not None
    rel = g.gyro.t_ns - synth.start_ns
    assert len(rel) == len(w.gyro)
    assert np.abs(rel - w.gyro.t_ns).max() < 5_000_000
    assert rel[0] == pytest.approx(w.gyro.t_ns[0], abs=1_000)  # STMP of the first sample is exact


def test_start_time_off_the_frame_grid_is_within_one_frame(tmp_path: Path, synth) -> None:
    start = synth.start_ns + 20_000_000  # 20 ms into a frame
    w = synth.write(tmp_path / "s.MP4", start_time_ns=start)
    g = read_gopro(w.path)
    assert g.start_t_ns is not None
    assert 0 <= start - g.start_t_ns < synth.frame_ns
    assert g.creation_time_ns == start // 1_000_000_000 * 1_000_000_000


def test_imu_table_schema_and_rows(written, synth) -> None:
    g = read_gopro(written.path)
    t = imu_table(g, "vid-1")
    assert t.schema.equals(IMU_SCHEMA)
    assert t.num_rows == len(written.gyro)
    assert set(t.column("video_id").to_pylist()) == {"vid-1"}
    assert t.column("t_ns").to_numpy()[0] == synth.start_ns + written.gyro.t_ns[0]
    az = t.column("az").to_numpy()
    assert np.abs(az - written.accl.xyz[:, 2]).max() <= 0.5 / HERO9_ACCL_SCAL + 1e-12


def test_gyro_at_twice_the_accel_rate_interpolates_accel(tmp_path: Path, synth) -> None:
    w = synth.write(tmp_path / "h5.MP4", accl_rate=200.0, gyro_rate=400.0)
    g = read_gopro(w.path)
    assert g.accl is not None and g.gyro is not None
    assert g.gyro.rate_hz == pytest.approx(2 * g.accl.rate_hz, rel=1e-3)
    t = imu_table(g, "h5")
    tn = t.column("t_ns").to_numpy()
    assert np.all(np.diff(tn) > 0)
    assert tn[0] >= g.accl.t_ns[0] and tn[-1] <= g.accl.t_ns[-1]  # no extrapolation
    assert t.num_rows >= len(w.gyro) - 2
    truth = synth.accl_signal(tn - synth.start_ns)
    acc = np.stack([t.column(c).to_numpy() for c in ("ax", "ay", "az")], axis=1)
    assert np.abs(acc - truth).max() < 2e-3  # linear interpolation of a smooth signal + quantization


def test_udta_gpmf_and_telemetry_track_layout(written) -> None:
    m = read_movie(written.path)
    assert m.boxes[-1].type == "moov"
    klvs = parse_klv(m.udta["GPMF"])
    found = {k.key: decode_strings(k)[0] for k in klvs[0].walk() if k.key in ("CASN", "MINF")}
    assert found == {"CASN": "C3441325123456", "MINF": "HERO9 Black"}
    t = telemetry_track(m)
    assert t is not None
    assert (t.handler_type, t.sample_format, t.timescale) == ("meta", "gpmd", 1000)
    assert t.samples.times.tolist() == [0, 1001, 2002]
    assert t.samples.durations.tolist() == [1001, 1001, 1001]
    tc = read_timecode(m)
    assert tc is not None and str(tc) == "18:56:53:12"
    # payloads interleave with the video: the second payload lies between video samples
    video = next(tr for tr in m.tracks if tr.handler_type == "vide")
    assert video.samples.offsets.min() < t.samples.offsets[1] < video.samples.offsets.max()
    # every payload: DEVC with DVID/DVNM, STRMs with STMP, TSMP (running total), STNM, ORIN, SIUN, SCAL
    with open(written.path, "rb") as f:
        f.seek(int(t.samples.offsets[1]))
        payload = parse_klv(f.read(int(t.samples.sizes[1])))
    devc = payload[0]
    assert [c.key for c in devc.children[:2]] == ["DVID", "DVNM"]
    accl = next(s for s in devc.find_all("STRM") if s.find("ACCL") is not None)
    assert [c.key for c in accl.children] == ["STMP", "TSMP", "STNM", "ORIN", "SIUN", "SCAL", "ACCL"]
    a = accl.find("ACCL")
    assert a is not None and (a.type_char, a.struct_size) == ("s", 6)


def test_phone_style_mp4_has_no_telemetry(tmp_path: Path, synth) -> None:
    w = synth.write(tmp_path / "phone.mp4", telemetry=False)
    m = read_movie(w.path)
    assert telemetry_track(m) is None
    assert "GPMF" not in m.udta
    with pytest.raises(GoProError, match="phone.mp4.*no GPMF telemetry track"):
        read_gopro(w.path)


def test_frames_are_streamed_and_reported(tmp_path: Path, synth) -> None:
    seen: list[int] = []

    def lazy():
        for i, fr in enumerate(synth.frames()):
            assert len(seen) == i  # the previous frame was written before this one is made
            yield fr

    synth.write(tmp_path / "p.MP4", frame_iter=lazy(), on_frame=seen.append)
    assert seen == list(range(1, synth.n_frames + 1))


def test_failed_write_leaves_no_file(tmp_path: Path, synth) -> None:
    def broken():
        yield from synth.frames(10)
        raise RuntimeError("renderer crashed")

    with pytest.raises(RuntimeError, match="renderer crashed"):
        synth.write(tmp_path / "bad.MP4", frame_iter=broken())
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="expected \\(48, 64, 3\\) uint8"):
        synth.write(tmp_path / "bad.MP4", frame_iter=iter([np.zeros((48, 64), np.uint8)]))
    assert list(tmp_path.iterdir()) == []


def test_writer_validates_inputs(tmp_path: Path, synth) -> None:
    with pytest.raises(ValueError, match="strictly increasing"):
        ImuSeries(np.array([0, 0], np.int64), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="shape"):
        ImuSeries(np.array([0, 1], np.int64), np.zeros((3, 3)))
    empty = ImuSeries(np.zeros(0, np.int64), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="accl and gyro"):
        write_gopro_mp4(
            tmp_path / "e.MP4",
            synth.frames(),
            fps=synth.fps,
            width=64,
            height=48,
            accl=empty,
            gyro=empty,
            serial="C1",
            start_time_ns=synth.start_ns,
        )
    with pytest.raises(ValueError, match="even"):
        synth.write(tmp_path / "o.MP4", width=63)
    assert not (tmp_path / "e.MP4").exists()


def test_ffprobe_lists_the_gpmd_data_stream(written) -> None:
    if shutil.which("ffprobe") is None:
        pytest.skip("ffprobe is not installed")
    out = subprocess.run(
        ["ffprobe", "-v", "error", "-show_entries", "stream=codec_type,codec_tag_string:stream_tags=handler_name,timecode",
         "-of", "compact", str(written.path)],
        capture_output=True, text=True, check=True, timeout=30,
    ).stdout  # fmt: skip
    assert "codec_type=data|codec_tag_string=gpmd|tag:handler_name=GoPro MET" in out
    assert "codec_tag_string=tmcd" in out and "timecode=18:56:53:12" in out


def test_py_gpmf_parser_decodes_the_same_imu(written) -> None:
    pgfp = pytest.importorskip("py_gpmf_parser")
    g = read_gopro(written.path)
    ex = pgfp.GoProTelemetryExtractor(str(written.path))
    ex.open_source()
    try:
        for key, stream in (("ACCL", g.accl), ("GYRO", g.gyro)):
            assert stream is not None
            data, t_s = ex.extract_data(key)
            assert data.shape == stream.xyz_stored.shape
            assert np.abs(data - stream.xyz_stored).max() < 1e-9  # ORIN-only file: stored order
            assert t_s[1] - t_s[0] == pytest.approx(0.005, rel=0.01)
    finally:
        ex.close()


def test_imu_table_needs_both_streams(written) -> None:
    g = read_gopro(written.path)
    g.gyro = None
    with pytest.raises(GoProError, match="no GYRO"):
        imu_table(g, "x")
    assert isinstance(IMU_SCHEMA, pa.Schema)
