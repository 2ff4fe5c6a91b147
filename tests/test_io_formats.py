"""PFM, COLMAP dense maps, MVSNet cams/pairs, PLY + vis, images, and atomic writes."""
from __future__ import annotations

import os
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from PIL import Image as PILImage
from plyfile import PlyData, PlyElement

from ibmvs.errors import FormatError, InputError
from ibmvs.io.atomic import atomic_open, atomic_write_bytes
from ibmvs.io.dense import read_dense_map, write_dense_map
from ibmvs.io.images import image_size, load_image, resolve_image_path
from ibmvs.io.mvsnet import read_cam_txt, read_pair_txt, write_cam_txt, write_pair_txt
from ibmvs.io.pfm import read_pfm, write_pfm
from ibmvs.io.ply import read_point_cloud, read_vis, write_point_cloud, write_vis


def _one_line_error(exc_type, func, *args, match: str, path: Path | None = None):
    with pytest.raises(exc_type, match=match) as info:
        func(*args)
    message = str(info.value)
    assert "\n" not in message
    if path is not None:
        assert str(path) in message
    return message


# ------------------------------------------------------------------------------------------------
# PFM
# ------------------------------------------------------------------------------------------------


def test_pfm_hand_made_bytes(tmp_path: Path) -> None:
    # 3x2 grey, little-endian: the bottom row (4 5 6) comes first in the file.
    path = tmp_path / "a.pfm"
    path.write_bytes(b"Pf\n3 2\n-1.0\n" + struct.pack("<6f", 4, 5, 6, 1, 2, 3))
    depth = read_pfm(path)
    assert depth.dtype == np.float32 and depth.shape == (2, 3)
    assert depth.tolist() == [[1, 2, 3], [4, 5, 6]]
    # 1x2 colour, big-endian (positive scale).
    path.write_bytes(b"PF\n1 2\n1.0\n" + struct.pack(">6f", 7, 8, 9, 1, 2, 3))
    rgb = read_pfm(path)
    assert rgb.shape == (2, 1, 3) and rgb[0, 0].tolist() == [1, 2, 3] and rgb[1, 0].tolist() == [7, 8, 9]


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("shape", [(4, 5), (4, 5, 3)])
def test_pfm_round_trip(tmp_path: Path, little_endian: bool, shape: tuple[int, ...]) -> None:
    array = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    array.flat[0] = np.inf
    path = tmp_path / "x.pfm"
    write_pfm(path, array, little_endian=little_endian)
    data = path.read_bytes()
    kind = b"PF" if len(shape) == 3 else b"Pf"
    header = kind + b"\n5 4\n" + (b"-1.0\n" if little_endian else b"1.0\n")
    assert data.startswith(header)
    # the strict size-line regex of MVSNet-family readers
    assert re.match(rb"^(\d+)\s(\d+)\s$", data.split(b"\n")[1] + b"\n")
    body = np.frombuffer(data[len(header) :], "<f4" if little_endian else ">f4").reshape(shape)
    np.testing.assert_array_equal(body[::-1], array)
    np.testing.assert_array_equal(read_pfm(path), array)


def test_pfm_bad_files(tmp_path: Path) -> None:
    path = tmp_path / "bad.pfm"
    for data, match in [
        (b"P6\n1 1\n-1\n" + b"\0" * 4, "identifier"),
        (b"Pf\n1 x\n-1\n" + b"\0" * 4, "size line"),
        (b"Pf\n1 1\n0\n" + b"\0" * 4, "non-zero"),
        (b"Pf\n1 1\nabc\n" + b"\0" * 4, "bad PFM scale"),
        (b"Pf\n2 2\n-1\n" + b"\0" * 12, "expected 16"),
        (b"Pf\n1 1\n-1\n" + b"\0" * 8, "expected 4"),
        (b"Pf", "no end of line"),
    ]:
        path.write_bytes(data)
        _one_line_error(FormatError, read_pfm, path, match=match, path=path)
    _one_line_error(InputError, read_pfm, tmp_path / "missing.pfm", match="not found")


# ------------------------------------------------------------------------------------------------
# COLMAP dense maps
# ------------------------------------------------------------------------------------------------


def test_dense_map_hand_made_layout(tmp_path: Path) -> None:
    width, height, channels = 3, 2, 2
    values = np.arange(width * height * channels, dtype="<f4")
    data = b"3&2&2&" + values.tobytes()
    path = tmp_path / "n.bin"
    path.write_bytes(data)
    array = read_dense_map(path)
    assert array.shape == (2, 3, 2) and array.dtype == np.float32
    for row in range(height):
        for col in range(width):
            for ch in range(channels):
                assert array[row, col, ch] == ch * width * height + row * width + col
    write_dense_map(tmp_path / "m.bin", array)
    assert (tmp_path / "m.bin").read_bytes() == data


def test_dense_map_single_channel(tmp_path: Path) -> None:
    depth = np.random.default_rng(1).random((5, 7)).astype(np.float32)
    path = tmp_path / "d.geometric.bin"
    write_dense_map(path, depth)
    assert path.read_bytes() == b"7&5&1&" + depth.astype("<f4").tobytes()
    back = read_dense_map(path)
    assert back.shape == (5, 7)
    np.testing.assert_array_equal(back, depth)
    write_dense_map(path, depth[:, :, None])
    np.testing.assert_array_equal(read_dense_map(path), depth)


def test_dense_map_bad_files(tmp_path: Path) -> None:
    path = tmp_path / "bad.bin"
    for data, match in [
        (b"3&2&", "header"),
        (b"a&2&1&" + b"\0" * 8, "header"),
        (b"2&2&1&" + b"\0" * 15, "expected 16"),
        (b"2&2&1&" + b"\0" * 17, "expected 16"),
        (b"0&2&1&", "empty"),
    ]:
        path.write_bytes(data)
        _one_line_error(FormatError, read_dense_map, path, match=match, path=path)


# ------------------------------------------------------------------------------------------------
# MVSNet cams and pairs
# ------------------------------------------------------------------------------------------------

_CAM_HEAD = """extrinsic
1 0 0 0.5
0 1 0 -1
0 0 1 2
0 0 0 1

intrinsic
800 0 320
0 810 240
0 0 1

"""


@pytest.mark.parametrize(
    ("depth_line", "two_values", "expected"),
    [
        ("425.0 2.5 192 935.0", "auto", (425.0, 935.0)),
        ("425.0 2.5 100", "auto", (425.0, 425.0 + 2.5 * 99)),
        ("425.0 2.5", "auto", (425.0, 425.0 + 2.5 * 191)),  # MVSNet DTU: min interval
        ("0.5 10.0", "auto", (0.5, 10.0)),  # min max
        ("0.5 10.0", "interval", (0.5, 0.5 + 10.0 * 191)),
        ("425.0 2.5", "max", (425.0, 2.5)),
    ],
)
def test_cam_depth_line_forms(tmp_path: Path, depth_line: str, two_values: str, expected) -> None:
    path = tmp_path / "00000000_cam.txt"
    path.write_text(_CAM_HEAD + depth_line + "\n")
    extrinsic, intrinsic, depth_min, depth_max = read_cam_txt(path, two_values=two_values)
    assert extrinsic.tolist() == [[1, 0, 0, 0.5], [0, 1, 0, -1], [0, 0, 1, 2], [0, 0, 0, 1]]
    assert intrinsic.tolist() == [[800, 0, 320], [0, 810, 240], [0, 0, 1]]
    assert (depth_min, depth_max) == pytest.approx(expected, rel=1e-12)


def test_cam_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    extrinsic = np.vstack([rng.normal(size=(3, 4)), [0, 0, 0, 1]])
    intrinsic = np.array([[rng.random() * 1000, 0, 320.5], [0, 999.25, 240.125], [0, 0, 1]])
    path = tmp_path / "cam.txt"
    write_cam_txt(path, extrinsic, intrinsic, 0.123456789, 98.7654321, num_depth=128)
    e, k, dmin, dmax = read_cam_txt(path)
    np.testing.assert_array_equal(e, extrinsic)
    np.testing.assert_array_equal(k, intrinsic)
    assert (dmin, dmax) == (0.123456789, 98.7654321)
    depth_tokens = path.read_text().split("\n")[-2].split()
    assert len(depth_tokens) == 4 and depth_tokens[2] == "128"
    assert float(depth_tokens[1]) == pytest.approx((98.7654321 - 0.123456789) / 127)


def test_cam_bad_files(tmp_path: Path) -> None:
    path = tmp_path / "cam.txt"
    for text, match in [
        ("intrinsic\n1 2 3\n", "not an MVSNet cam file"),
        (_CAM_HEAD.replace("810", "8x0") + "1 2\n", "not a number"),
        (_CAM_HEAD + "1 2 3 4 5\n", "5 numbers"),
        (_CAM_HEAD, "0 numbers"),
        (_CAM_HEAD + "1 2 0.5\n", "not a positive integer"),
    ]:
        path.write_text(text)
        _one_line_error(FormatError, read_cam_txt, path, match=match, path=path)


def test_pair_hand_made_and_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "pair.txt"
    path.write_text("3\n0\n2 1 0.5 2 1e-3\n1\n1 0 7.25\n\n2\n0\n")
    pairs = read_pair_txt(path)
    assert pairs == [(0, [(1, 0.5), (2, 0.001)]), (1, [(0, 7.25)]), (2, [])]
    write_pair_txt(tmp_path / "out.txt", pairs)
    assert read_pair_txt(tmp_path / "out.txt") == pairs
    assert (tmp_path / "out.txt").read_text().split("\n")[:3] == ["3", "0", "2 1 0.5 2 0.001"]


def test_pair_bad_files(tmp_path: Path) -> None:
    path = tmp_path / "pair.txt"
    for text, match in [
        ("2\n0\n1 1 0.5\n", "ends before"),
        ("1\n0\n3 1 0.5\n", "lists 3 source views"),
        ("1\n0\n1 1 0.5\n9\n", "1 unexpected values"),
        ("1\n0\n1 x 0.5\n", "not a non-negative integer"),
        ("1\n0\n1 1 abc\n", "not a number"),
        ("", "ends before"),
        ("99999999999\n", "claims 99999999999 views"),
    ]:
        path.write_text(text)
        _one_line_error(FormatError, read_pair_txt, path, match=match, path=path)


# ------------------------------------------------------------------------------------------------
# PLY and vis
# ------------------------------------------------------------------------------------------------


def _cloud(n: int = 50):
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(n, 3)).astype(np.uint8)
    return xyz, normals, rgb


@pytest.mark.parametrize("binary", [True, False])
def test_ply_colmap_layout(tmp_path: Path, binary: bool) -> None:
    xyz, normals, rgb = _cloud()
    path = tmp_path / "fused.ply"
    write_point_cloud(path, xyz, normals, rgb, binary=binary)
    header = path.read_bytes().split(b"end_header")[0].decode("ascii").splitlines()
    assert ("format binary_little_endian 1.0" if binary else "format ascii 1.0") in header
    props = [line for line in header if line.startswith(("element", "property"))]
    assert props == [
        "element vertex 50",
        "property float x",
        "property float y",
        "property float z",
        "property float nx",
        "property float ny",
        "property float nz",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
    ]
    vertex = PlyData.read(str(path))["vertex"]
    np.testing.assert_array_equal(np.stack([vertex["x"], vertex["y"], vertex["z"]], 1), xyz)
    np.testing.assert_array_equal(np.stack([vertex["nx"], vertex["ny"], vertex["nz"]], 1), normals)
    np.testing.assert_array_equal(np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1), rgb)
    cloud = read_point_cloud(path)
    np.testing.assert_array_equal(cloud["xyz"], xyz)
    np.testing.assert_array_equal(cloud["normals"], normals)
    np.testing.assert_array_equal(cloud["rgb"], rgb)
    assert cloud["rgb"].dtype == np.uint8 and cloud["xyz"].dtype == np.float32


def test_ply_optional_fields_and_foreign_files(tmp_path: Path) -> None:
    xyz, _, _ = _cloud(7)
    write_point_cloud(tmp_path / "a.ply", xyz)
    cloud = read_point_cloud(tmp_path / "a.ply")
    assert set(cloud) == {"xyz"}
    np.testing.assert_array_equal(cloud["xyz"], xyz)
    write_point_cloud(tmp_path / "empty.ply", np.zeros((0, 3)))
    assert read_point_cloud(tmp_path / "empty.ply")["xyz"].shape == (0, 3)
    # big-endian doubles with an extra element, written by plyfile directly
    dtype = [("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("q", "u1")]
    vertices = np.array([(1.5, 2.5, 3.5, 9), (4.0, 5.0, 6.0, 8)], dtype=dtype)
    faces = np.array([([0, 1, 1],)], dtype=[("vertex_indices", "O")])
    PlyData(
        [PlyElement.describe(vertices, "vertex"), PlyElement.describe(faces, "face")], byte_order=">"
    ).write(str(tmp_path / "b.ply"))
    cloud = read_point_cloud(tmp_path / "b.ply")
    assert cloud["xyz"].tolist() == [[1.5, 2.5, 3.5], [4, 5, 6]] and cloud["xyz"].dtype == np.float64


def test_ply_bad_files(tmp_path: Path) -> None:
    path = tmp_path / "bad.ply"
    path.write_bytes(b"not a ply at all")
    _one_line_error(FormatError, read_point_cloud, path, match="not a readable PLY", path=path)
    path.write_bytes(b"ply\nformat ascii 1.0\nelement face 0\nproperty float a\nend_header\n")
    _one_line_error(FormatError, read_point_cloud, path, match="no 'vertex'", path=path)
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float a\nend_header\n1\n")
    _one_line_error(FormatError, read_point_cloud, path, match="no x, y, z", path=path)
    write_point_cloud(path, *_cloud(5))
    path.write_bytes(path.read_bytes()[:-10])
    _one_line_error(FormatError, read_point_cloud, path, match="not a readable PLY", path=path)
    _one_line_error(InputError, read_point_cloud, tmp_path / "none.ply", match="not found")
    with pytest.raises(ValueError, match="normals must have shape"):
        write_point_cloud(tmp_path / "x.ply", np.zeros((3, 3)), normals=np.zeros((2, 3)))


def test_vis_hand_made_and_round_trip(tmp_path: Path) -> None:
    data = struct.pack("<Q", 3) + struct.pack("<I", 2) + struct.pack("<2I", 0, 5) + struct.pack("<I", 0)
    data += struct.pack("<I", 1) + struct.pack("<I", 4294967295)
    path = tmp_path / "fused.ply.vis"
    path.write_bytes(data)
    lists = read_vis(path)
    assert [a.tolist() for a in lists] == [[0, 5], [], [4294967295]]
    assert all(a.dtype == np.uint32 for a in lists)
    write_vis(tmp_path / "out.vis", lists)
    assert (tmp_path / "out.vis").read_bytes() == data
    write_vis(tmp_path / "empty.vis", [])
    assert (tmp_path / "empty.vis").read_bytes() == struct.pack("<Q", 0) and read_vis(tmp_path / "empty.vis") == []


def test_vis_bad_files(tmp_path: Path) -> None:
    path = tmp_path / "bad.vis"
    for data, match in [
        (b"\1\0\0", "shorter than"),
        (struct.pack("<Q", 5) + struct.pack("<2I", 1, 0), "claims 5 points"),
        (struct.pack("<Q", 2) + struct.pack("<3I", 1, 0, 3), "lists 3 images"),
        (struct.pack("<Q", 1) + struct.pack("<3I", 1, 0, 3), "unexpected bytes"),
        (struct.pack("<Q", 1) + b"\1\0\0\0\0", "not a multiple of 4"),
    ]:
        path.write_bytes(data)
        _one_line_error(FormatError, read_vis, path, match=match, path=path)


# ------------------------------------------------------------------------------------------------
# images
# ------------------------------------------------------------------------------------------------


def _pattern(h: int = 6, w: int = 8) -> np.ndarray:
    rng = np.random.default_rng(4)
    return rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def test_load_image_modes(tmp_path: Path) -> None:
    rgb8 = _pattern()
    PILImage.fromarray(rgb8).save(tmp_path / "rgb.png")
    out = load_image(tmp_path / "rgb.png")
    assert out.shape == (6, 8, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, rgb8 / 255.0, atol=1e-7)

    rgba = np.concatenate([rgb8, np.full((6, 8, 1), 17, np.uint8)], axis=2)
    PILImage.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
    np.testing.assert_allclose(load_image(tmp_path / "rgba.png"), rgb8 / 255.0, atol=1e-7)

    grey = rgb8[:, :, 0]
    PILImage.fromarray(grey, "L").save(tmp_path / "grey.png")
    out = load_image(tmp_path / "grey.png")
    assert out.shape == (6, 8, 3)
    for c in range(3):
        np.testing.assert_allclose(out[:, :, c], grey / 255.0, atol=1e-7)

    grey16 = (np.arange(48, dtype=np.uint16).reshape(6, 8) * 1361).astype(np.uint16)
    PILImage.fromarray(grey16).save(tmp_path / "grey16.png")
    np.testing.assert_allclose(load_image(tmp_path / "grey16.png")[:, :, 1], grey16 / 65535.0, atol=1e-7)
    PILImage.fromarray(grey16).save(tmp_path / "grey16.tif")
    np.testing.assert_allclose(load_image(tmp_path / "grey16.tif")[:, :, 2], grey16 / 65535.0, atol=1e-7)

    f32 = np.linspace(-0.5, 1.5, 48, dtype=np.float32).reshape(6, 8)
    PILImage.fromarray(f32, "F").save(tmp_path / "float.tif")
    np.testing.assert_allclose(load_image(tmp_path / "float.tif")[:, :, 0], np.clip(f32, 0, 1), atol=1e-7)

    pal = PILImage.fromarray(rgb8).convert("P", palette=PILImage.Palette.ADAPTIVE, colors=8)
    pal.save(tmp_path / "pal.png")
    expected = np.asarray(pal.convert("RGB")) / 255.0
    np.testing.assert_allclose(load_image(tmp_path / "pal.png"), expected, atol=1e-7)

    PILImage.fromarray(rgb8).save(tmp_path / "rgb.jpg", quality=95)
    out = load_image(tmp_path / "rgb.jpg")
    assert out.shape == (6, 8, 3) and 0.0 <= out.min() and out.max() <= 1.0

    PILImage.fromarray(grey > 128).save(tmp_path / "bw.png")
    np.testing.assert_array_equal(load_image(tmp_path / "bw.png")[:, :, 0], (grey > 128).astype(np.float32))


def test_exif_orientation_is_not_applied(tmp_path: Path) -> None:
    """COLMAP ignores EXIF orientation: the stored 8x6 grid stays 8 wide, 6 high."""
    rgb8 = _pattern(6, 8)
    exif = PILImage.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    PILImage.fromarray(rgb8).save(tmp_path / "rot.jpg", exif=exif, quality=100)
    assert PILImage.open(tmp_path / "rot.jpg").getexif()[0x0112] == 6
    assert image_size(tmp_path / "rot.jpg") == (8, 6)
    PILImage.fromarray(rgb8).save(tmp_path / "plain.jpg", quality=100)  # same pixels, no EXIF
    out = load_image(tmp_path / "rot.jpg")
    assert out.shape == (6, 8, 3)
    np.testing.assert_array_equal(out, load_image(tmp_path / "plain.jpg"))
    # a reader that honoured the tag would give the transposed grid
    from PIL import ImageOps

    assert ImageOps.exif_transpose(PILImage.open(tmp_path / "rot.jpg")).size == (6, 8)


def test_image_errors(tmp_path: Path) -> None:
    _one_line_error(InputError, load_image, tmp_path / "missing.png", match="not found")
    (tmp_path / "noise.jpg").write_bytes(os.urandom(200))
    _one_line_error(InputError, load_image, tmp_path / "noise.jpg", match="cannot read the image")
    _one_line_error(InputError, image_size, tmp_path / "noise.jpg", match="cannot read the image")
    PILImage.fromarray(_pattern(40, 40)).save(tmp_path / "full.png")
    (tmp_path / "cut.png").write_bytes((tmp_path / "full.png").read_bytes()[:300])
    _one_line_error(InputError, load_image, tmp_path / "cut.png", match="cannot", path=tmp_path / "cut.png")
    (tmp_path / "dir.png").mkdir()
    _one_line_error(InputError, load_image, tmp_path / "dir.png", match="not a file")


def test_image_size_reads_header(tmp_path: Path) -> None:
    PILImage.fromarray(_pattern(5, 9)).save(tmp_path / "a.png")
    assert image_size(tmp_path / "a.png") == (9, 5)


def test_resolve_image_path(tmp_path: Path) -> None:
    images = tmp_path / "images"
    (images / "sub").mkdir(parents=True)
    (images / "a.jpg").write_bytes(b"x")
    (images / "sub" / "b.jpg").write_bytes(b"x")
    outside = tmp_path / "secret"
    outside.mkdir()
    (outside / "s.jpg").write_bytes(b"x")
    (images / "link_in.jpg").symlink_to(images / "sub" / "b.jpg")
    (images / "link_out.jpg").symlink_to(outside / "s.jpg")
    (images / "dir_out").symlink_to(outside)
    (images / "dir_in").symlink_to(images / "sub")

    assert resolve_image_path(images, "a.jpg") == images / "a.jpg"
    assert resolve_image_path(images, "sub/b.jpg") == images / "sub" / "b.jpg"
    assert resolve_image_path(images, "link_in.jpg") == images / "link_in.jpg"
    assert resolve_image_path(images, "dir_in/b.jpg") == images / "dir_in" / "b.jpg"
    for name, match in [
        ("../secret/s.jpg", "'..'"),
        ("sub/../../secret/s.jpg", "'..'"),
        (str(outside / "s.jpg"), "absolute"),
        ("/etc/passwd", "absolute"),
        ("C:\\images\\a.jpg", "absolute"),
        ("link_out.jpg", "symbolic link"),
        ("dir_out/s.jpg", "symbolic link"),
        ("missing.jpg", "not found"),
        ("sub", "not a file"),
        ("", "empty"),
    ]:
        _one_line_error(InputError, resolve_image_path, images, name, match=match)
    _one_line_error(InputError, resolve_image_path, tmp_path / "nope", "a.jpg", match="image folder not found")


# ------------------------------------------------------------------------------------------------
# atomic writes
# ------------------------------------------------------------------------------------------------


def test_atomic_write_keeps_old_file_on_failure(tmp_path: Path) -> None:
    path = tmp_path / "out.bin"
    atomic_write_bytes(path, b"old")
    with pytest.raises(RuntimeError):
        with atomic_open(path, "wb") as f:
            f.write(b"new but incomplete")
            raise RuntimeError("interrupted")
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]  # no temporary left
    with atomic_open(path, "w") as f:
        f.write("text\n")
    assert path.read_bytes() == b"text\n"
    umask = os.umask(0)
    os.umask(umask)
    assert (path.stat().st_mode & 0o777) == (0o666 & ~umask)
