"""Property-based tests: truncated and corrupted files must give a clean error or a parse.

Every file reader of ``ibmvs.io`` is fed mutations (truncation, flipped / overwritten / inserted /
deleted bytes, replaced text tokens) of a valid file. The only exceptions allowed out are
``FormatError`` and ``InputError``, whose message must be one line naming the file.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image as PILImage
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ibmvs.errors import FormatError, InputError
from ibmvs.io.colmap import (
    Camera,
    Image,
    Point3D,
    SparseModel,
    read_cameras_bin,
    read_cameras_txt,
    read_images_bin,
    read_images_txt,
    read_points3D_bin,
    read_points3D_txt,
    write_model,
)
from ibmvs.io.dense import read_dense_map, write_dense_map
from ibmvs.io.images import image_size, load_image
from ibmvs.io.mvsnet import read_cam_txt, read_pair_txt, write_cam_txt, write_pair_txt
from ibmvs.io.pfm import read_pfm, write_pfm
from ibmvs.io.ply import read_point_cloud, read_vis, write_point_cloud, write_vis

#: Examples per reader; set IBMVS_FUZZ_EXAMPLES (e.g. 5000) for a deeper run by hand.
FUZZ = settings(
    max_examples=int(os.environ.get("IBMVS_FUZZ_EXAMPLES", "60")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


def _small_model() -> SparseModel:
    rng = np.random.default_rng(0)
    cameras = {
        1: Camera(1, "PINHOLE", 64, 48, np.array([50.0, 51.0, 32.0, 24.0])),
        4: Camera(4, "OPENCV", 64, 48, np.array([50.0, 51.0, 32.0, 24.0, 0.01, -0.02, 0.001, 0.0])),
        2: Camera(2, "SIMPLE_RADIAL", 64, 48, np.array([50.0, 32.0, 24.0, -0.03])),
    }
    q1, q2, q3 = np.array([1.0, 0, 0, 0]), np.array([0.6, 0.8, 0, 0]), np.array([0, 0, 1.0, 0])
    images = {
        9: Image(9, q1, np.zeros(3), 1, "a.jpg", rng.random((4, 2)) * 60, np.array([0, -1, 1, -1])),
        3: Image(3, q2, np.ones(3), 4, "sub/b.jpg", rng.random((3, 2)) * 60, np.array([1, 0, -1])),
        5: Image(5, q3, np.ones(3), 2, "c.jpg"),
    }
    rgb = np.array([1, 2, 3], np.uint8)
    points = {
        0: Point3D(0, np.array([0.1, 0.2, 3.0]), rgb, 0.5, np.array([9, 3]), np.array([0, 1])),
        1: Point3D(1, np.array([1.0, -1.0, 4.0]), rgb, 0.25, np.array([9, 3]), np.array([2, 0])),
    }
    return SparseModel(cameras, images, points)


@pytest.fixture(scope="module")
def samples(tmp_path_factory) -> dict[str, bytes]:
    """Valid files of every format, as bytes."""
    root = tmp_path_factory.mktemp("fuzz_samples")
    model = _small_model()
    write_model(model, root / "bin", ".bin")
    write_model(model, root / "txt", ".txt")
    rng = np.random.default_rng(1)
    write_pfm(root / "grey.pfm", rng.random((3, 4)))
    write_pfm(root / "rgb.pfm", rng.random((2, 3, 3)), little_endian=False)
    write_dense_map(root / "depth.bin", rng.random((3, 4)))
    write_dense_map(root / "normal.bin", rng.random((2, 3, 3)))
    xyz, normals = rng.random((6, 3)), rng.random((6, 3))
    rgb = rng.integers(0, 256, (6, 3)).astype(np.uint8)
    write_point_cloud(root / "bin.ply", xyz, normals, rgb)
    write_point_cloud(root / "ascii.ply", xyz, normals, rgb, binary=False)
    write_vis(root / "fused.ply.vis", [np.array([0, 2], np.uint32), np.array([], np.uint32), np.array([1], np.uint32)])
    write_cam_txt(root / "cam.txt", np.eye(4), np.array([[50, 0, 32], [0, 50, 24], [0, 0, 1.0]]), 0.5, 10.0)
    write_pair_txt(root / "pair.txt", [(0, [(1, 0.5), (2, 0.25)]), (1, [(0, 0.5)]), (2, [])])
    pixels = rng.integers(0, 256, (6, 8, 3)).astype(np.uint8)
    PILImage.fromarray(pixels).save(root / "img.png")
    PILImage.fromarray(pixels).save(root / "img.jpg", quality=90)
    PILImage.fromarray(pixels[:, :, 0].astype(np.uint16) * 257).save(root / "img.tif")
    files = {f"{d}/{n}.{d}": root / d / f"{n}.{d}" for d in ("bin", "txt") for n in ("cameras", "images", "points3D")}
    for name in ("grey.pfm", "rgb.pfm", "depth.bin", "normal.bin", "bin.ply", "ascii.ply", "fused.ply.vis",
                 "cam.txt", "pair.txt", "img.png", "img.jpg", "img.tif"):
        files[name] = root / name
    return {key: path.read_bytes() for key, path in files.items()}


CASES = [
    ("bin/cameras.bin", read_cameras_bin),
    ("bin/images.bin", read_images_bin),
    ("bin/points3D.bin", read_points3D_bin),
    ("txt/cameras.txt", read_cameras_txt),
    ("txt/images.txt", read_images_txt),
    ("txt/points3D.txt", read_points3D_txt),
    ("grey.pfm", read_pfm),
    ("rgb.pfm", read_pfm),
    ("depth.bin", read_dense_map),
    ("normal.bin", read_dense_map),
    ("bin.ply", read_point_cloud),
    ("ascii.ply", read_point_cloud),
    ("fused.ply.vis", read_vis),
    ("cam.txt", read_cam_txt),
    ("pair.txt", read_pair_txt),
    ("img.png", load_image),
    ("img.jpg", load_image),
    ("img.tif", load_image),
    ("img.tif", image_size),
]

_TOKENS = ["", "-1", "0", "nan", "inf", "-inf", "1e999", "abc", "18446744073709551615", "4294967295",
           "99999999999999999999", "1.5", "#", "\udcff", "PINHOLE", "UNKNOWN", "&", "\n", "  ", "-0"]


@st.composite
def mutations(draw, data: bytes) -> bytes:
    kind = draw(st.sampled_from(["truncate", "flip", "overwrite", "insert", "delete", "token", "token"]))
    n = len(data)
    if kind == "truncate":
        return data[: draw(st.integers(0, max(n - 1, 0)))]
    pos = draw(st.integers(0, max(n - 1, 0)))
    if kind == "flip":
        out = bytearray(data)
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, max(n - 1, 0)))
            out[i] ^= 1 << draw(st.integers(0, 7))
        return bytes(out)
    if kind == "overwrite":
        chunk = draw(st.binary(min_size=1, max_size=12))
        return data[:pos] + chunk + data[pos + len(chunk) :]
    if kind == "insert":
        return data[:pos] + draw(st.binary(min_size=1, max_size=12)) + data[pos:]
    if kind == "delete":
        return data[:pos] + data[pos + draw(st.integers(1, 12)) :]
    # replace one whitespace-separated token (meaningful for text; harmless for binary)
    tokens = re.split(rb"(\s+)", data)
    words = [i for i, t in enumerate(tokens) if t and not t.isspace()]
    if not words:
        return data
    i = draw(st.sampled_from(words))
    tokens[i] = draw(st.sampled_from(_TOKENS)).encode("utf-8", "surrogateescape")
    return b"".join(tokens)


@pytest.mark.parametrize(("sample", "reader"), CASES, ids=[f"{c[0]}-{c[1].__name__}" for c in CASES])
@FUZZ
@given(data=st.data())
def test_corrupted_files_give_clean_errors(samples, tmp_path_factory, sample: str, reader, data) -> None:
    original = samples[sample]
    mutated = data.draw(mutations(original), label="mutated")
    folder = tmp_path_factory.getbasetemp() / "fuzz_case"
    folder.mkdir(exist_ok=True)
    path = folder / Path(sample).name
    path.write_bytes(mutated)
    try:
        reader(path)
    except (FormatError, InputError) as e:
        message = str(e)
        assert "\n" not in message and str(path) in message, message


@pytest.mark.parametrize(("sample", "reader"), CASES, ids=[f"{c[0]}-{c[1].__name__}" for c in CASES])
def test_samples_parse_and_truncations_give_clean_errors(samples, tmp_path, sample: str, reader) -> None:
    """The valid sample reads; every strict prefix (at most 400 of them) reads or fails cleanly."""
    path = tmp_path / Path(sample).name
    data = samples[sample]
    path.write_bytes(data)
    reader(path)
    step = max(1, len(data) // 400)
    for cut in range(0, len(data), step):
        path.write_bytes(data[:cut])
        try:
            reader(path)
        except (FormatError, InputError):
            pass
