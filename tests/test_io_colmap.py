"""COLMAP sparse model I/O: round trips, hand-made bytes, bad input, and pycolmap cross-checks."""
from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from ibmvs.errors import FormatError, InputError
from ibmvs.io.colmap import (
    CAMERA_MODELS,
    INVALID_POINT3D_ID,
    Camera,
    Image,
    Point3D,
    SparseModel,
    find_model_dir,
    read_cameras_bin,
    read_cameras_txt,
    read_images_bin,
    read_images_txt,
    read_model,
    read_points3D_bin,
    read_points3D_txt,
    validate_model,
    write_model,
)


def random_quaternion(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def make_model(seed: int = 0, names_with_spaces: bool = False) -> SparseModel:
    """Every camera model with random parameters; image ids with gaps, unsorted; an image without
    observations; consistent tracks (each track element points at a 2D point that points back)."""
    rng = np.random.default_rng(seed)
    cameras = {}
    for k, (model, (_, names)) in enumerate(CAMERA_MODELS.items()):
        cam_id = 3 * k + 5  # gaps
        params = rng.normal(size=len(names)) * 0.1 + 100.0 * rng.random(len(names))
        cameras[cam_id] = Camera(cam_id, model, int(rng.integers(16, 5000)), int(rng.integers(16, 5000)), params)
    cam_ids = list(cameras)
    image_ids = [42, 7, 1000, 3, 2**32 - 2, 8]  # unsorted, gaps, the largest valid id
    names = ["b.jpg", "sub/dir/a.png", "c_ü.JPG", "DSC_0001.JPG", "e.tif", "no_obs.jpg"]
    if names_with_spaces:
        names[0] = "with space.jpg"
    images = {}
    for iid, name in zip(image_ids, names):
        n2d = 0 if name == "no_obs.jpg" else int(rng.integers(40, 60))  # some stay unobserved (-1)
        images[iid] = Image(
            iid,
            random_quaternion(rng),
            rng.normal(size=3) * 5,
            cam_ids[int(rng.integers(len(cam_ids)))],
            name,
            rng.random((n2d, 2)) * 1000,
            np.full(n2d, -1, np.int64),
        )
    points = {}
    free = {iid: list(rng.permutation(len(im.xys))) for iid, im in images.items()}
    point_ids = [int(x) for x in rng.choice(10**6, size=30, replace=False)] + [2**40 + 17]
    for pid in point_ids:
        candidates = [iid for iid in image_ids if free[iid]]
        length = int(rng.integers(2, min(5, len(candidates)) + 1))
        track_images = [candidates[j] for j in rng.choice(len(candidates), size=length, replace=False)]
        idxs = []
        for iid in track_images:
            idx = int(free[iid].pop())
            images[iid].point3D_ids[idx] = pid
            idxs.append(idx)
        points[pid] = Point3D(
            pid,
            rng.normal(size=3) * 10,
            rng.integers(0, 256, size=3).astype(np.uint8),
            float(rng.random()),
            np.array(track_images, np.int64),
            np.array(idxs, np.int64),
        )
    points[123456789] = Point3D(123456789, np.array([1.0, 2.0, 3.0]), np.array([0, 0, 255], np.uint8), 0.5)
    return SparseModel(cameras, images, points)


def assert_models_equal(a: SparseModel, b: SparseModel) -> None:
    """Exact equality, including dict order (the file order)."""
    assert list(a.cameras) == list(b.cameras)
    for ca, cb in zip(a.cameras.values(), b.cameras.values()):
        assert (ca.id, ca.model, ca.width, ca.height) == (cb.id, cb.model, cb.width, cb.height)
        np.testing.assert_array_equal(ca.params, cb.params)
        assert cb.params.dtype == np.float64
    assert list(a.images) == list(b.images)
    for ia, ib in zip(a.images.values(), b.images.values()):
        assert (ia.id, ia.camera_id, ia.name) == (ib.id, ib.camera_id, ib.name)
        np.testing.assert_array_equal(ia.qvec, ib.qvec)
        np.testing.assert_array_equal(ia.tvec, ib.tvec)
        np.testing.assert_array_equal(np.asarray(ia.xys).reshape(-1, 2), ib.xys)
        np.testing.assert_array_equal(ia.point3D_ids, ib.point3D_ids)
        assert ib.xys.shape == (len(ib.point3D_ids), 2) and ib.point3D_ids.dtype == np.int64
    assert list(a.points3D) == list(b.points3D)
    for pa, pb in zip(a.points3D.values(), b.points3D.values()):
        assert pa.id == pb.id
        np.testing.assert_array_equal(pa.xyz, pb.xyz)
        np.testing.assert_array_equal(pa.rgb, pb.rgb)
        assert pb.rgb.dtype == np.uint8
        assert pa.error == pb.error
        np.testing.assert_array_equal(pa.image_ids, pb.image_ids)
        np.testing.assert_array_equal(pa.point2D_idxs, pb.point2D_idxs)


# ------------------------------------------------------------------------------------------------
# round trips
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".bin", ".txt"])
def test_round_trip_every_camera_model(tmp_path: Path, ext: str) -> None:
    model = make_model(names_with_spaces=(ext == ".bin"))
    assert validate_model(model) == []
    write_model(model, tmp_path, ext)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{n}{ext}" for n in ("cameras", "images", "points3D"))
    assert_models_equal(model, read_model(tmp_path))


def test_bin_to_txt_to_bin_is_identical(tmp_path: Path) -> None:
    model = make_model(seed=3)
    write_model(model, tmp_path / "a", ".bin")
    write_model(read_model(tmp_path / "a"), tmp_path / "b", ".txt")
    write_model(read_model(tmp_path / "b"), tmp_path / "c", ".bin")
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "c" / name).read_bytes()


def test_empty_model_round_trip(tmp_path: Path) -> None:
    for ext in (".bin", ".txt"):
        write_model(SparseModel({}, {}, {}), tmp_path / ext[1:], ext)
        model = read_model(tmp_path / ext[1:])
        assert (model.cameras, model.images, model.points3D) == ({}, {}, {})


def test_nan_and_inf_are_read_and_reported(tmp_path: Path) -> None:
    model = make_model(seed=1)
    cam = next(iter(model.cameras.values()))
    cam.params[0] = np.nan
    image = next(iter(model.images.values()))
    image.tvec[1] = np.inf
    point = next(iter(model.points3D.values()))
    point.xyz[2] = -np.inf
    for ext in (".bin", ".txt"):
        write_model(model, tmp_path / ext[1:], ext)
        back = read_model(tmp_path / ext[1:])
        assert math.isnan(back.cameras[cam.id].params[0])
        assert back.images[image.id].tvec[1] == np.inf
        assert back.points3D[point.id].xyz[2] == -np.inf
        problems = validate_model(back)
        assert any(f"camera {cam.id}" in p and "non-finite" in p for p in problems)
        assert any(f"image {image.id}" in p and "non-finite pose" in p for p in problems)
        assert any("non-finite coordinates" in p and str(point.id) in p for p in problems)


def test_validate_model_finds_inconsistencies() -> None:
    model = make_model(seed=2)
    image = next(im for im in model.images.values() if len(im.point3D_ids))
    image.qvec = image.qvec * 1.1
    image.camera_id = 999
    image.point3D_ids[0] = 77777777  # no such point
    problems = validate_model(model)
    assert any("quaternion norm 1.1" in p for p in problems)
    assert any("camera 999 does not exist" in p for p in problems)
    assert any("missing 3D points (first: 77777777)" in p for p in problems)


# ------------------------------------------------------------------------------------------------
# hand-made files (independent of our writers)
# ------------------------------------------------------------------------------------------------


def test_hand_made_binary_files(tmp_path: Path) -> None:
    cams = struct.pack("<Q", 1) + struct.pack("<IiQQ", 9, 1, 640, 480) + struct.pack("<4d", 500, 501, 320, 240)
    (tmp_path / "cameras.bin").write_bytes(cams)
    imgs = (
        struct.pack("<Q", 2)
        + struct.pack("<I4d3dI", 5, 1, 0, 0, 0, 1, 2, 3, 9)
        + b"x/y.png\0"
        + struct.pack("<Q", 2)
        + struct.pack("<ddQ", 1.5, 2.5, 2**64 - 1)
        + struct.pack("<ddQ", 3.5, 4.5, 11)
        + struct.pack("<I4d3dI", 2, 0, 1, 0, 0, 0, 0, 0, 9)
        + "ä.jpg".encode()
        + b"\0"
        + struct.pack("<Q", 0)
    )
    (tmp_path / "images.bin").write_bytes(imgs)
    pts = struct.pack("<Q", 1) + struct.pack("<Q3d3Bd", 11, 0.1, 0.2, 0.3, 10, 20, 30, 0.75) + struct.pack("<Q", 1)
    pts += struct.pack("<II", 5, 1)
    (tmp_path / "points3D.bin").write_bytes(pts)
    model = read_model(tmp_path)
    cam = model.cameras[9]
    assert (cam.model, cam.width, cam.height, cam.params.tolist()) == ("PINHOLE", 640, 480, [500, 501, 320, 240])
    assert list(model.images) == [5, 2]
    im = model.images[5]
    assert im.name == "x/y.png" and im.camera_id == 9
    assert im.xys.tolist() == [[1.5, 2.5], [3.5, 4.5]] and im.point3D_ids.tolist() == [-1, 11]
    assert im.tvec.tolist() == [1, 2, 3] and model.images[2].qvec.tolist() == [0, 1, 0, 0]
    assert model.images[2].name == "ä.jpg" and model.images[2].xys.shape == (0, 2)
    pt = model.points3D[11]
    assert pt.xyz.tolist() == [0.1, 0.2, 0.3] and pt.rgb.tolist() == [10, 20, 30] and pt.error == 0.75
    assert pt.image_ids.tolist() == [5] and pt.point2D_idxs.tolist() == [1]
    assert validate_model(model) == []
    # Our writer reproduces these bytes exactly.
    write_model(model, tmp_path / "out", ".bin")
    for name, data in (("cameras.bin", cams), ("images.bin", imgs), ("points3D.bin", pts)):
        assert (tmp_path / "out" / name).read_bytes() == data


def test_hand_made_text_files(tmp_path: Path) -> None:
    (tmp_path / "cameras.txt").write_text(
        "# a comment\n\n1 SIMPLE_RADIAL 100 80 90.5 50 40 -0.01\r\n  2 EQUIRECTANGULAR 2000 1000 2000 1000\n"
    )
    (tmp_path / "images.txt").write_text(
        "# Image list\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "10 1 0 0 0 0 0 0 1 first.jpg\n"
        "\n"  # empty 2D-point line of image 10: must not be skipped
        "\n"
        "# between images\n"
        "3 0.5 0.5 0.5 0.5 1 2 3 2 dir/second image.jpg\n"
        "1.0 2.0 -1 3.0 4.0 18446744073709551615 5 6 7\n"
        "20 1 0 0 0 0 0 1 1 last.jpg\n"  # ends right after the header line
    )
    (tmp_path / "points3D.txt").write_text("# c\n7 1 2 3 255 0 12 0.25 3 2\n8 nan inf -inf 0 0 0 1\n")
    model = read_model(tmp_path)
    assert model.cameras[1].params.tolist() == [90.5, 50, 40, -0.01]
    assert model.cameras[2].model == "EQUIRECTANGULAR"
    assert list(model.images) == [10, 3, 20]
    assert model.images[10].xys.shape == (0, 2)
    im = model.images[3]
    assert im.name == "dir/second image.jpg" and im.camera_id == 2
    assert im.xys.tolist() == [[1, 2], [3, 4], [5, 6]] and im.point3D_ids.tolist() == [-1, -1, 7]
    assert model.images[20].xys.shape == (0, 2) and model.images[20].tvec.tolist() == [0, 0, 1]
    assert model.points3D[7].image_ids.tolist() == [3] and model.points3D[7].point2D_idxs.tolist() == [2]
    assert model.points3D[7].rgb.tolist() == [255, 0, 12]
    assert np.isnan(model.points3D[8].xyz[0]) and model.points3D[8].image_ids.size == 0


def test_large_ids_and_invalid_marker_round_trip(tmp_path: Path) -> None:
    model = make_model()
    im = model.images[2**32 - 2]
    assert im.point3D_ids.size
    write_model(model, tmp_path, ".bin")
    raw = (tmp_path / "images.bin").read_bytes()
    assert struct.pack("<Q", INVALID_POINT3D_ID) in raw
    assert (read_images_bin(tmp_path / "images.bin")[2**32 - 2].point3D_ids == im.point3D_ids).all()


# ------------------------------------------------------------------------------------------------
# model folders
# ------------------------------------------------------------------------------------------------


def test_sparse_and_sparse0_and_bin_preferred(tmp_path: Path) -> None:
    model = make_model()
    write_model(model, tmp_path / "sparse" / "0", ".bin")
    other = make_model(seed=9)
    write_model(other, tmp_path / "sparse" / "0", ".txt")  # both formats: .bin wins, like COLMAP
    assert find_model_dir(tmp_path / "sparse") == (tmp_path / "sparse" / "0", ".bin")
    assert_models_equal(model, read_model(tmp_path / "sparse"))
    assert_models_equal(model, read_model(tmp_path / "sparse" / "0"))
    (tmp_path / "sparse" / "0" / "points3D.bin").unlink()  # incomplete .bin set: falls back to .txt
    assert_models_equal(other, read_model(tmp_path / "sparse" / "0"))


def test_rigs_and_frames_are_ignored(tmp_path: Path) -> None:
    model = make_model()
    write_model(model, tmp_path, ".bin")
    (tmp_path / "rigs.bin").write_bytes(b"\xff" * 13)
    (tmp_path / "frames.bin").write_bytes(b"garbage")
    (tmp_path / "rigs.txt").write_text("not a rig\n")
    assert_models_equal(model, read_model(tmp_path))


def test_model_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such folder"):
        read_model(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no COLMAP model"):
        read_model(tmp_path / "empty")
    write_model(make_model(), tmp_path / "two" / "0")
    write_model(make_model(), tmp_path / "two" / "1")
    with pytest.raises(InputError, match="holds 2 models"):
        read_model(tmp_path / "two")
    write_model(make_model(), tmp_path / "part")
    (tmp_path / "part" / "images.bin").unlink()
    with pytest.raises(InputError, match="incomplete COLMAP model"):
        read_model(tmp_path / "part")


# ------------------------------------------------------------------------------------------------
# bad input: a one-line FormatError that names the file
# ------------------------------------------------------------------------------------------------


def _format_error(reader, path: Path, match: str) -> None:
    with pytest.raises(FormatError, match=match) as info:
        reader(path)
    message = str(info.value)
    assert str(path) in message and "\n" not in message


def test_bad_binary_files(tmp_path: Path) -> None:
    model = make_model()
    write_model(model, tmp_path, ".bin")
    cams = (tmp_path / "cameras.bin").read_bytes()
    imgs = (tmp_path / "images.bin").read_bytes()
    pts = (tmp_path / "points3D.bin").read_bytes()
    bad = tmp_path / "bad.bin"

    bad.write_bytes(struct.pack("<Q", 1) + struct.pack("<IiQQ", 1, 99, 10, 10) + b"\0" * 64)
    _format_error(read_cameras_bin, bad, "unknown camera model id 99")
    bad.write_bytes(cams[:-3])
    _format_error(read_cameras_bin, bad, "truncated")
    bad.write_bytes(cams + b"\0\0")
    _format_error(read_cameras_bin, bad, "2 unexpected bytes")
    bad.write_bytes(struct.pack("<Q", 10**12) + cams[8:])
    _format_error(read_cameras_bin, bad, "claims 1000000000000 cameras")
    bad.write_bytes(b"\x01\x00")
    _format_error(read_cameras_bin, bad, "truncated")

    bad.write_bytes(imgs[: len(imgs) // 2])
    _format_error(read_images_bin, bad, "truncated")
    head = struct.pack("<Q", 1) + struct.pack("<I4d3dI", 1, 1, 0, 0, 0, 0, 0, 0, 1)
    bad.write_bytes(head + b"abcdefghijklmnop")
    _format_error(read_images_bin, bad, "no terminating NUL")
    bad.write_bytes(head + b"\xff\xfe.jpg\0" + struct.pack("<Q", 0))
    _format_error(read_images_bin, bad, "not valid UTF-8")
    bad.write_bytes(head + b"a.jpg\0" + struct.pack("<Q", 2**60))
    _format_error(read_images_bin, bad, "truncated")

    bad.write_bytes(pts[:-1])
    _format_error(read_points3D_bin, bad, "truncated")
    bad.write_bytes(pts + b"\0" * 8)
    _format_error(read_points3D_bin, bad, "unexpected bytes")

    with pytest.raises(InputError, match="file not found"):
        read_cameras_bin(tmp_path / "nope.bin")


@pytest.mark.parametrize(
    ("reader", "text", "match"),
    [
        (read_cameras_txt, "1 NOT_A_MODEL 10 10 1 2 3\n", "unknown camera model 'NOT_A_MODEL'"),
        (read_cameras_txt, "1 PINHOLE 10 10 1 2 3\n", "PINHOLE\\) needs 4 parameters, got 3"),
        (read_cameras_txt, "1 PINHOLE 10 10 1 2 3 x\n", "'x' is not a number"),
        (read_cameras_txt, "1 PINHOLE 10.5 10 1 2 3 4\n", "WIDTH '10.5' is not an integer"),
        (read_cameras_txt, "1 PINHOLE\n", "line 1: expected"),
        (read_cameras_txt, "1 PINHOLE 10 10 1 2 3 4\n1 PINHOLE 10 10 1 2 3 4\n", "duplicate camera id 1"),
        (read_images_txt, "1 1 0 0 0 0 0 0 1\n\n", "line 1: expected 'IMAGE_ID"),
        (read_images_txt, "1 1 0 0 0 0 0 0 1 a.jpg\n1 2\n", "expected triplets"),
        (read_images_txt, "1 1 0 0 0 0 0 0 1 a.jpg\n1 2 3.5\n", "POINT3D_ID '3.5' is not an integer"),
        (read_images_txt, "1 1 0 0 0 0 0 0 1 a.jpg\n1 2 -2\n", "negative"),
        (read_images_txt, "1 1 0 0 0 0 0 0 1 a.jpg\n1 2 99999999999999999999\n", "out of range"),
        (read_images_txt, "-1 1 0 0 0 0 0 0 1 a.jpg\n\n", "IMAGE_ID -1 is out of range"),
        (read_images_txt, "4294967295 1 0 0 0 0 0 0 1 a.jpg\n\n", "IMAGE_ID 4294967295 is out of range"),
        (read_images_txt, "1 1 0 0 0 0 0 0 1 a.jpg\n2 1 0 0 0 0 0 0 1 b.jpg\n", "expected triplets"),
        (read_points3D_txt, "1 0 0 0 1 2 3 0.5 1\n", "expected 'POINT3D_ID"),
        (read_points3D_txt, "1 0 0 0 1 2 300 0.5\n", "colour value 300 is out of range"),
        (read_points3D_txt, "1 0 0 0 1 2 3 0.5 1 -4\n", "track value -4 is out of range"),
        (read_points3D_txt, "1 0 0 z 1 2 3 0.5\n", "'z' is not a number"),
    ],
)
def test_malformed_text_lines(tmp_path: Path, reader, text: str, match: str) -> None:
    path = tmp_path / "model.txt"
    path.write_text(text)
    _format_error(reader, path, match)


def test_text_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "images.txt"
    path.write_bytes(b"1 1 0 0 0 0 0 0 1 \xff.jpg\n\n")
    _format_error(read_images_txt, path, "not UTF-8")


# ------------------------------------------------------------------------------------------------
# cross-checks against pycolmap (an independent reader and writer)
# ------------------------------------------------------------------------------------------------


def assert_matches_pycolmap(ours: SparseModel, rec) -> None:
    assert set(ours.cameras) == set(rec.cameras)
    for cid, cam in ours.cameras.items():
        ref = rec.cameras[cid]
        assert ref.model.name == cam.model and (ref.width, ref.height) == (cam.width, cam.height)
        np.testing.assert_array_equal(np.asarray(ref.params), cam.params)
    assert set(ours.images) == set(rec.reg_image_ids())  # legacy files hold registered images only
    for iid, im in ours.images.items():
        ref = rec.images[iid]
        assert (ref.name, ref.camera_id) == (im.name, im.camera_id)
        pose = ref.cam_from_world()
        x, y, z, w = np.asarray(pose.rotation.quat)  # pycolmap stores (x, y, z, w)
        np.testing.assert_array_equal([w, x, y, z], im.qvec)  # pycolmap keeps the stored values
        np.testing.assert_array_equal(np.asarray(pose.translation), im.tvec)
        xys = np.array([p.xy for p in ref.points2D]).reshape(-1, 2)
        ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in ref.points2D], np.int64)
        np.testing.assert_array_equal(xys, im.xys)
        np.testing.assert_array_equal(ids, im.point3D_ids)
    assert set(ours.points3D) == set(rec.points3D)
    for pid, pt in ours.points3D.items():
        ref = rec.points3D[pid]
        np.testing.assert_array_equal(np.asarray(ref.xyz), pt.xyz)
        np.testing.assert_array_equal(np.asarray(ref.color), pt.rgb)
        assert ref.error == pytest.approx(pt.error, abs=0)
        track = sorted((e.image_id, e.point2D_idx) for e in ref.track.elements)
        assert track == sorted(zip(pt.image_ids.tolist(), pt.point2D_idxs.tolist()))


@pytest.mark.parametrize("ext", [".bin", ".txt"])
def test_pycolmap_reads_what_we_write(tmp_path: Path, ext: str) -> None:
    pycolmap = pytest.importorskip("pycolmap")
    model = make_model(seed=5)
    write_model(model, tmp_path, ext)
    assert_matches_pycolmap(model, pycolmap.Reconstruction(str(tmp_path)))


@pytest.mark.parametrize("kind", ["binary", "text"])
def test_we_read_what_pycolmap_writes(tmp_path: Path, kind: str) -> None:
    pycolmap = pytest.importorskip("pycolmap")
    model = make_model(seed=5)
    write_model(model, tmp_path / "in", ".bin")
    rec = pycolmap.Reconstruction(str(tmp_path / "in"))
    (tmp_path / "out").mkdir()
    getattr(rec, f"write_{kind}")(str(tmp_path / "out"))  # newer pycolmap adds rigs/frames: ignored
    ours = read_model(tmp_path / "out")
    assert_matches_pycolmap(ours, rec)
    assert_matches_pycolmap(model, rec)


def test_lund_door_against_pycolmap(shared_data: Path, tmp_path: Path) -> None:
    pycolmap = pytest.importorskip("pycolmap")
    src = shared_data / "lund_door" / "colmap_ground_truth"
    if not src.is_dir():
        pytest.skip("lund_door model not present")
    ours = read_model(src)
    assert (len(ours.cameras), len(ours.images), len(ours.points3D)) == (1, 12, 11384)
    cam = ours.cameras[1]
    assert cam.model == "SIMPLE_RADIAL" and (cam.width, cam.height) == (1296, 1936)
    assert validate_model(ours) == []
    rec = pycolmap.Reconstruction(str(src))
    assert_matches_pycolmap(ours, rec)
    # and through our binary writer
    write_model(ours, tmp_path / "ours", ".bin")
    assert_models_equal(ours, read_model(tmp_path / "ours"))
    assert_matches_pycolmap(ours, pycolmap.Reconstruction(str(tmp_path / "ours")))
    # an unregistered image: pycolmap leaves it out of images.* and writes rigs/frames files
    rec.deregister_frame(3)
    for kind in ("binary", "text"):
        (tmp_path / kind).mkdir()
        getattr(rec, f"write_{kind}")(str(tmp_path / kind))
        back = read_model(tmp_path / kind)
        assert 3 not in back.images and len(back.images) == 11
        assert_matches_pycolmap(back, rec)


def test_camera_table_matches_pycolmap() -> None:
    pycolmap = pytest.importorskip("pycolmap")
    for name, (model_id, params) in CAMERA_MODELS.items():
        model = getattr(pycolmap.CameraModelId, name)
        assert int(model.value) == model_id
        cam = pycolmap.Camera.create_from_model_id(1, model, 100.0, 64, 48)
        assert len(cam.params) == len(params), name
        assert [p.strip() for p in cam.params_info.split(",")] == list(params), name
