"""The TUM RGB-D folder reader (shared.tum_rgbd) on 16 real frames of freiburg1_rpy (tests/data).

Pairing and counts are checked against values read off the fixture's rgb.txt / depth.txt by hand;
every bad-input case runs on a copy of the fixture in tmp_path with one thing broken.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.messages import RgbdFrame
from shared.tum_rgbd import (PUBLISHED, ROS_DEFAULT, TumRgbdError, associate, camera_for_folder, is_tum_rgbd,
                             open_tum_rgbd)

FIXTURE = Path(__file__).parent / "data" / "tum_fr1_rpy_mini"


def _lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


@pytest.fixture
def copy(tmp_path):
    """A writable copy of the fixture (folder name keeps 'fr1')."""
    d = tmp_path / "tum_fr1_copy"
    shutil.copytree(FIXTURE, d)
    return d


# ----------------------------------------------------------------------------------------------
def test_fixture_is_small_and_does_not_point_outside():
    size = sum(f.stat().st_size for f in FIXTURE.rglob("*") if f.is_file())
    assert size < 5e6
    for name in ("rgb.txt", "depth.txt"):
        for ln in _lines(FIXTURE / name):
            assert not ln.split()[1].startswith(("/", ".."))


def test_pairing_and_counts_on_the_fixture():
    tum = open_tum_rgbd(FIXTURE)
    assert is_tum_rgbd(FIXTURE) and not is_tum_rgbd(FIXTURE / "rgb")
    assert tum.camera_source == "published fr1"
    assert len(tum) == 16 and tum.stats.color_lines == 16 and tum.stats.depth_lines == 16
    assert not tum.stats.skipped
    # hand-checked from the two lists: first pair depth 1305031241.647584 for colour .661658,
    # second pair depth .747102 for colour .729700, last pair depth 2.675202 for colour 2.661782
    assert tum.pairs[0].t == pytest.approx(1305031241.661658, abs=1e-6)
    assert tum.pairs[0].dt == pytest.approx(1305031241.647584 - 1305031241.661658, abs=1e-6)
    assert tum.pairs[1].dt == pytest.approx(1305031241.747102 - 1305031241.729700, abs=1e-6)
    assert tum.pairs[15].dt == pytest.approx(1305031242.675202 - 1305031242.661782, abs=1e-6)
    assert all(abs(p.dt) < 0.02 for p in tum.pairs)
    frames = list(tum.frames())
    assert [f.seq for f in frames] == list(range(16))
    assert np.all(np.diff([f.t for f in frames]) > 0)
    assert tum.stats.frames == 16
    f = frames[0]
    assert isinstance(f, RgbdFrame) and (f.width, f.height) == (640, 480)
    # depth: raw 16-bit units / 5000 -> millimetres, rounded
    raw = cv2.imread(str(tum.pairs[0].depth), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(f.depth_mm(), np.round(raw / 5.0).astype(np.uint16))
    # colour: rgb8 (the JPEG decoded, channels swapped from OpenCV's BGR)
    bgr = cv2.imread(str(tum.pairs[0].rgb), cv2.IMREAD_COLOR)
    assert np.array_equal(f.color_array(), bgr[:, :, ::-1])
    # truth and accelerometer: every line of the slices
    t, p, q = tum.truth
    assert t.size == len(_lines(FIXTURE / "groundtruth.txt")) and p.shape == (t.size, 3) and q.shape == (t.size, 4)
    assert t[0] < tum.pairs[0].t and t[-1] > tum.pairs[-1].t
    ta, a = tum.accel
    assert ta.size == len(_lines(FIXTURE / "accelerometer.txt")) and a.shape == (ta.size, 3)
    assert 9.0 < np.median(np.linalg.norm(a, axis=1)) < 10.6  # gravity, m/s^2


def test_associate_is_one_to_one_closest_first():
    # colour 0.00 and 0.01 both want depth 0.005 (equally close: the first wins); 0.01 has
    # 0.025 within 0.02 s; colour 0.10 has nothing closer than 0.02 s; depth 0.3 is left over
    pairs = associate([0.0, 0.01, 0.10], [0.005, 0.025, 0.3], 0.02)
    assert pairs == [(0, 0), (1, 1)]
    assert associate([], [1.0]) == [] and associate([1.0], []) == []


def test_unpaired_frames_are_counted(copy):
    depth = (copy / "depth.txt").read_text().splitlines()
    # drop the depth of colour .729700 (its other neighbours are 48 ms and 68 ms away) and add a
    # depth image far from any colour image
    kept = [ln for ln in depth if "1305031241.747102" not in ln]
    kept.append("1305031250.000000 depth/1305031241.647584.png")
    (copy / "depth.txt").write_text("\n".join(kept) + "\n")
    tum = open_tum_rgbd(copy)
    assert len(tum) == 15
    assert tum.stats.skipped["unpaired_color"] == 1 and tum.stats.skipped["unpaired_depth"] == 1
    assert all(abs(p.t - 1305031241.729700) > 1e-6 for p in tum.pairs)
    assert len(list(tum.frames())) == 15


# ----------------------------------------------------------------------------------------------
def test_intrinsics_from_the_folder_name(tmp_path, capsys):
    for name, key in (("rgbd_dataset_freiburg1_rpy", "fr1"), ("FR2-desk", "fr2"), ("my_freiburg3_office", "fr3"),
                      ("tum-rgbd-fr1-rpy-15hz", "fr1")):
        cam, scale, src = camera_for_folder(tmp_path / name)
        (fx, fy, cx, cy), d = PUBLISHED[key]
        assert src == f"published {key}" and scale == 5000.0
        assert (cam.fx, cam.fy, cam.cx, cam.cy) == (fx, fy, cx, cy) and cam.distortion == list(d)
        assert (cam.width, cam.height) == (640, 480)
    assert capsys.readouterr().err == ""
    for name in ("my_recording", "frame1", "fr12", "fr4"):  # not a benchmark camera: ROS defaults, warned
        cam, _, src = camera_for_folder(tmp_path / name)
        assert src == "ROS defaults" and (cam.fx, cam.fy, cam.cx, cam.cy) == ROS_DEFAULT[0]
        assert cam.distortion == [0.0] * 5
        err = capsys.readouterr().err
        assert "warning" in err and "ROS default" in err and err.count("\n") == 1


def test_camera_toml_wins(copy, capsys):
    (copy / "camera.toml").write_text("fx = 600.0\nfy = 601.0\ncx = 320.5\ncy = 240.5\ndepth_scale = 1000.0\n"
                                      "distortion = [0.1, -0.2, 0.001, 0.002, 0.05]\n")
    tum = open_tum_rgbd(copy)
    c = tum.camera
    assert tum.camera_source == "camera.toml" and tum.depth_scale == 1000.0
    assert (c.fx, c.fy, c.cx, c.cy) == (600.0, 601.0, 320.5, 240.5)
    assert c.distortion == [0.1, -0.2, 0.001, 0.002, 0.05]
    f = next(tum.frames())  # depth_scale 1000: raw units are millimetres
    raw = cv2.imread(str(tum.pairs[0].depth), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(f.depth_mm(), raw)
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("text, words", [("fx = 600.0\nfy = 600.0\ncx = 1.0\ncy = 1.0\nfoo = 1\n", "foo"),
                                         ("fx = 600.0\ncx = 1.0\ncy = 1.0\n", "fy"),
                                         ("fx = -1.0\nfy = 600.0\ncx = 1.0\ncy = 1.0\n", "fx"),
                                         ("fx = 600.0\nfy = 600.0\ncx = 1.0\ncy = 1.0\ndistortion = [1.0]\n",
                                          "distortion"),
                                         ("fx = = 1\n", "TOML")])
def test_bad_camera_toml_is_a_clear_error(copy, text, words):
    (copy / "camera.toml").write_text(text)
    with pytest.raises(TumRgbdError) as e:
        open_tum_rgbd(copy)
    msg = str(e.value)
    assert "camera.toml" in msg and words.lower() in msg.lower() and "\n" not in msg


# ----------------------------------------------------------------------------------------------
def test_missing_image_is_counted_and_skipped(copy):
    victim = _lines(copy / "rgb.txt")[5].split()[1]
    (copy / victim).unlink()
    tum = open_tum_rgbd(copy)
    frames = list(tum.frames())
    assert len(frames) == 15 and 5 not in [f.seq for f in frames]
    assert dict(tum.stats.skipped) == {"missing_file": 1}
    assert any(victim in ex for ex in tum.stats.examples)


def test_truncated_png_is_counted_and_skipped(copy, capfd):
    victim = copy / _lines(copy / "depth.txt")[3].split()[1]
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    tum = open_tum_rgbd(copy)
    frames = list(tum.frames())
    assert len(frames) == 15 and 3 not in [f.seq for f in frames]
    assert dict(tum.stats.skipped) == {"corrupt_image": 1}
    assert "libpng" not in capfd.readouterr().err  # caught before the decoder complains


def test_truncated_jpeg_and_garbage_are_corrupt(copy):
    a = copy / _lines(copy / "rgb.txt")[2].split()[1]
    a.write_bytes(a.read_bytes()[:5000])
    b = copy / _lines(copy / "rgb.txt")[7].split()[1]
    b.write_bytes(b"this is not an image")
    tum = open_tum_rgbd(copy)
    assert len(list(tum.frames())) == 14 and dict(tum.stats.skipped) == {"corrupt_image": 2}


def test_depth_of_the_wrong_size_or_format_is_counted(copy):
    d = _lines(copy / "depth.txt")
    cv2.imwrite(str(copy / d[4].split()[1]), np.full((240, 320), 5000, np.uint16))  # half size
    cv2.imwrite(str(copy / d[9].split()[1]), np.full((480, 640), 200, np.uint8))  # 8-bit
    tum = open_tum_rgbd(copy)
    frames = list(tum.frames())
    assert len(frames) == 14 and {4, 9}.isdisjoint(f.seq for f in frames)
    assert dict(tum.stats.skipped) == {"wrong_size": 1, "wrong_format": 1}
    assert any("320x240" in ex and "640x480" in ex for ex in tum.stats.examples)


def test_timestamps_out_of_order_are_dropped_and_counted(copy):
    rgb = (copy / "rgb.txt").read_text().splitlines()
    body = [i for i, ln in enumerate(rgb) if ln.strip() and not ln.startswith("#")]
    i, j = body[6], body[7]
    rgb[i], rgb[j] = rgb[j], rgb[i]  # frame 7 listed before frame 6: frame 6 is now out of order
    dup = rgb[body[10]]
    rgb.insert(body[10] + 1, dup)  # and a duplicated line
    (copy / "rgb.txt").write_text("\n".join(rgb) + "\n")
    tum = open_tum_rgbd(copy)
    frames = list(tum.frames())
    assert tum.stats.skipped["out_of_order_color"] == 2
    assert tum.stats.skipped["unpaired_depth"] == 1  # the dropped colour image's depth
    assert len(frames) == 15 and np.all(np.diff([f.t for f in frames]) > 0)


def test_not_a_tum_folder_is_a_one_line_error(tmp_path):
    with pytest.raises(TumRgbdError, match="rgb.txt") as e:
        open_tum_rgbd(tmp_path)
    assert "\n" not in str(e.value)
    with pytest.raises(TumRgbdError, match="not a directory"):
        open_tum_rgbd(tmp_path / "nothing")


@pytest.mark.parametrize("line, words", [("1305031241.9 rgb/a.jpg extra", "rgb.txt:5"),
                                         ("yesterday rgb/a.jpg", "rgb.txt:5"), ("nan rgb/a.jpg", "finite")])
def test_unreadable_rgb_txt_names_file_and_line(copy, line, words):
    rgb = (copy / "rgb.txt").read_text().splitlines()
    rgb.insert(4, line)  # file line 5
    (copy / "rgb.txt").write_text("\n".join(rgb) + "\n")
    with pytest.raises(TumRgbdError, match=words.replace(".", r"\.")) as e:
        open_tum_rgbd(copy)
    assert isinstance(e.value, ValueError) and "\n" not in str(e.value)


def test_unreadable_groundtruth_names_file_and_line(copy):
    gt = (copy / "groundtruth.txt").read_text().splitlines()
    gt[10] = "1305031241.7 1 2 3"
    (copy / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    with pytest.raises(TumRgbdError, match=r"groundtruth\.txt:11"):
        open_tum_rgbd(copy)
