"""``ibmvs inspect`` on generated models, on every kind of bad input, and on the real lund_door model."""
from __future__ import annotations

import json
import struct
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image as PILImage

from ibmvs.io.colmap import write_model
from ibmvs_cli.main import cli, main
from tests.test_scene import make_model
from tests.test_view_selection import brute_force_scores


def write_workspace(root, model, ext=".bin", image_size=None):
    """``root/sparse`` (the model) and ``root/images`` (grey PNGs of each camera's size)."""
    write_model(model, root / "sparse", ext)
    (root / "images").mkdir(exist_ok=True)
    for img in model.images.values():
        cam = model.cameras[img.camera_id]
        size = image_size or (cam.width, cam.height)
        path = root / "images" / img.name
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.exists():
            PILImage.new("RGB", size, (90, 90, 90)).save(path)
    return root / "sparse"


def run_main(argv, capsys):
    """The console entry point in-process: ``(exit code, stdout, stderr)``."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    out = capsys.readouterr()
    return info.value.code, out.out, out.err


def assert_clean_failure(code, err, expect_in=None):
    assert code == 2
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert lines, "no message on stderr"
    assert all(line.startswith(("error:", "warning:")) for line in lines), lines
    assert any(line.startswith("error:") for line in lines)
    if expect_in:
        assert expect_in in err, err


def expected_views(model, num_src=4):
    """Depth ranges and sources computed here in float64 from the model's own poses."""
    xyz = np.array([p.xyz for p in model.points3D.values()])
    images = list(model.images.values())
    centers = np.array([im.center() for im in images])
    obs = [np.arange(len(xyz))] * len(images)
    scores = brute_force_scores(centers.tolist(), xyz.tolist(), obs)
    out = []
    for i, im in enumerate(images):
        z = (xyz @ im.rotation().T + im.tvec)[:, 2]
        order = sorted((j for j in range(len(images)) if j != i and scores[i, j] > 0), key=lambda j: (-scores[i, j], j))
        out.append(((0.75 * np.percentile(z, 1), 1.25 * np.percentile(z, 99)), order[:num_src], scores[i]))
    return out


@pytest.fixture
def workspace(tmp_path):
    model = make_model(distorted=True)
    return write_workspace(tmp_path, model), model


def test_inspect_json_content(workspace):
    sparse, model = workspace
    result = CliRunner().invoke(cli, ["inspect", str(sparse), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["image_dir"] == str(sparse.parent / "images")
    assert report["num_points"] == 40 and report["num_errors"] == 0 and report["problems"] == []
    cams = {c["id"]: c for c in report["cameras"]}
    assert cams[1]["model"] == "PINHOLE" and cams[1]["params"] == {"fx": 50.0, "fy": 52.0, "cx": 32.0, "cy": 24.0}
    assert cams[2]["model"] == "SIMPLE_RADIAL" and cams[2]["params"]["k"] == -0.05
    assert (cams[1]["needs_undistortion"], cams[2]["needs_undistortion"]) == (False, True)
    assert (cams[2]["width"], cams[2]["height"]) == (64, 48)
    images = report["images"]
    assert [im["id"] for im in images] == list(model.images)
    assert [im["name"] for im in images] == [im.name for im in model.images.values()]
    names = [im["name"] for im in images]
    for im, (rng, src, scores), mim in zip(images, expected_views(model), model.images.values()):
        assert im["camera_id"] == mim.camera_id
        assert (im["num_observations"], im["num_points3D"], im["num_points2D"]) == (40, 40, 42)
        np.testing.assert_allclose(im["depth_range"], rng, rtol=1e-12)
        assert im["depth_range_origin"] == "points"
        assert [s["name"] for s in im["sources"]] == [names[j] for j in src]
        np.testing.assert_allclose([s["score"] for s in im["sources"]], scores[src], rtol=1e-9)


def test_inspect_text_output(workspace):
    sparse, model = workspace
    result = CliRunner().invoke(cli, ["inspect", str(sparse)])
    assert result.exit_code == 0, result.output
    out = result.stdout
    assert "1: PINHOLE 64x48 fx=50 fy=52 cx=32 cy=24" in out
    assert "2: SIMPLE_RADIAL 64x48 f=50 cx=32 cy=24 k=-0.05  [distorted: needs undistortion]" in out
    assert "registered images (6):" in out and "points: 40" in out
    assert "10: img_00.png  camera 1  40 observations of 40 points (42 2D points)" in out
    assert out.count("sources: ") == 6
    assert "problems: 0 errors, 0 warnings" in out


def test_inspect_num_src_and_depth_range_override(workspace):
    sparse, model = workspace
    result = CliRunner().invoke(cli, ["inspect", str(sparse), "--json", "--num-src", "2", "--depth-range", "1.5,30"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    for im, (_, src, _) in zip(report["images"], expected_views(model, num_src=2)):
        assert len(im["sources"]) == 2 and [s["id"] for s in im["sources"]] == [list(model.images)[j] for j in src]
        assert im["depth_range"] == [1.5, 30.0] and im["depth_range_origin"] == "override"


@pytest.mark.parametrize("value", ["5", "0,1", "3,2", "nan,4", "a,b"])
def test_bad_depth_range_option(workspace, capsys, value):
    sparse, _ = workspace
    code, out, err = run_main(["inspect", str(sparse), "--depth-range", value], capsys)
    assert code == 2 and "--depth-range" in err and "Traceback" not in err


def test_images_option_and_txt_model(tmp_path, capsys):
    model = make_model()
    write_model(model, tmp_path / "model" / "0", ".txt")  # sparse/0 layout, text files
    write_workspace(tmp_path / "elsewhere", model)
    code, out, err = run_main(["inspect", str(tmp_path / "model"), "--images", str(tmp_path / "elsewhere" / "images"), "--json"], capsys)
    assert code == 0, err
    report = json.loads(out)
    assert report["image_dir"] == str(tmp_path / "elsewhere" / "images") and len(report["images"]) == 6


def test_no_image_folder_is_a_warning(tmp_path, capsys):
    write_model(make_model(), tmp_path / "sparse", ".bin")
    code, out, err = run_main(["inspect", str(tmp_path / "sparse")], capsys)
    assert code == 0
    assert err.strip().splitlines() == ["warning: no image folder given or found; images were not checked"]


# ---------------------------------------------------------------------------------------------
# Bad input: exit code 2, one line per problem, no traceback
# ---------------------------------------------------------------------------------------------


def test_missing_folder(tmp_path, capsys):
    code, out, err = run_main(["inspect", str(tmp_path / "nope")], capsys)
    assert_clean_failure(code, err, "nope")
    assert len(err.strip().splitlines()) == 1


def test_missing_images_folder_option(workspace, capsys):
    sparse, _ = workspace
    code, out, err = run_main(["inspect", str(sparse), "--images", str(sparse.parent / "nothing")], capsys)
    assert_clean_failure(code, err, "nothing")
    assert len(err.strip().splitlines()) == 1


def test_truncated_cameras_bin(workspace, capsys):
    sparse, _ = workspace
    data = (sparse / "cameras.bin").read_bytes()
    (sparse / "cameras.bin").write_bytes(data[: len(data) - 5])
    code, out, err = run_main(["inspect", str(sparse)], capsys)
    assert_clean_failure(code, err, "cameras.bin")
    assert len(err.strip().splitlines()) == 1


def test_unknown_model_id(workspace, capsys):
    sparse, _ = workspace
    data = bytearray((sparse / "cameras.bin").read_bytes())
    struct.pack_into("<i", data, 8 + 4, 99)  # first camera's model id
    (sparse / "cameras.bin").write_bytes(bytes(data))
    code, out, err = run_main(["inspect", str(sparse)], capsys)
    assert_clean_failure(code, err, "99")
    assert len(err.strip().splitlines()) == 1


def test_malformed_images_txt(tmp_path, capsys):
    sparse = write_workspace(tmp_path, make_model(), ext=".txt")
    lines = (sparse / "images.txt").read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if line and not line.startswith("#"))
    lines[first] = lines[first].replace(" ", " x", 1)  # QW is not a number
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    code, out, err = run_main(["inspect", str(sparse)], capsys)
    assert_clean_failure(code, err, "images.txt")
    assert len(err.strip().splitlines()) == 1


def _first_image(model):
    return next(iter(model.images.values()))


@pytest.mark.parametrize(
    "case, expect",
    [
        ("nan_param", "non-finite parameters"),
        ("inf_translation", "non-finite pose"),
        ("non_unit_quaternion", "quaternion norm"),
        ("missing_image", "image file not found"),
        ("wrong_size", "image is 32x48"),
        ("dotdot_name", ".."),
        ("fisheye", "OPENCV_FISHEYE"),
    ],
)
def test_invalid_scene_is_reported(tmp_path, capsys, case, expect):
    model = make_model()
    img = _first_image(model)
    if case == "nan_param":
        model.cameras[1].params[1] = float("nan")
    elif case == "inf_translation":
        img.tvec = np.array([0.0, 0.0, np.inf])
    elif case == "non_unit_quaternion":
        img.qvec = img.qvec * (1 + 1e-4)
    elif case == "dotdot_name":
        img.name = "../escape.png"
    elif case == "fisheye":
        model.cameras[1].model = "OPENCV_FISHEYE"
        model.cameras[1].params = np.array([50.0, 50.0, 32.0, 24.0, 0.01, 0.0, 0.0, 0.0])
    sparse = write_workspace(tmp_path / "ws", model, image_size=(32, 48) if case == "wrong_size" else None)
    if case == "missing_image":
        (sparse.parent / "images" / img.name).unlink()
    code, out, err = run_main(["inspect", str(sparse)], capsys)
    assert_clean_failure(code, err, expect)
    assert out  # the report is still printed


def test_every_problem_is_listed(tmp_path, capsys):
    model = make_model()
    images = list(model.images.values())
    model.cameras[1].params[0] = float("nan")
    images[1].qvec = images[1].qvec * 1.01
    images[2].name = "gone.png"
    sparse = write_workspace(tmp_path, model, image_size=(60, 40))  # every image of the wrong size
    (sparse.parent / "images" / "gone.png").unlink()
    code, out, err = run_main(["inspect", str(sparse), "--json"], capsys)
    assert code == 2
    report = json.loads(out)
    errors = [p for p in report["problems"] if p["severity"] == "error"]
    # 1 NaN parameter + 1 quaternion + 1 missing image + 5 wrong sizes
    assert len(errors) == 8, errors
    assert report["num_errors"] == 8
    assert len([line for line in err.splitlines() if line.startswith("error:")]) == 8
    assert report["cameras"][0]["params"]["fx"] is None  # NaN is not valid JSON


def test_subprocess_exit_codes(tmp_path):
    env_cmd = [sys.executable, "-m", "ibmvs_cli", "inspect"]
    r = subprocess.run(env_cmd + [str(tmp_path / "missing")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("error: ")
    model = make_model()
    _first_image(model).qvec = _first_image(model).qvec * 2
    sparse = write_workspace(tmp_path / "ws", model)
    r = subprocess.run(env_cmd + [str(sparse)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [
        line for line in r.stderr.strip().splitlines() if line.startswith("error: ") and "quaternion norm 2" in line
    ]
    assert len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run(env_cmd + [str(write_workspace(tmp_path / "ok", make_model()))], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stderr == ""


# ---------------------------------------------------------------------------------------------
# The real lund_door model
# ---------------------------------------------------------------------------------------------


def test_lund_door(shared_data, capsys):
    sparse = shared_data / "lund_door" / "colmap_ground_truth"
    code, out, err = run_main(["inspect", str(sparse), "--json"], capsys)
    assert code == 0, err
    report = json.loads(out)
    assert report["image_dir"] == str(shared_data / "lund_door" / "images")  # found beside the model
    (cam,) = report["cameras"]
    assert cam["model"] == "SIMPLE_RADIAL" and cam["needs_undistortion"] is True
    assert (cam["width"], cam["height"]) == (1296, 1936) and cam["params"]["k"] == pytest.approx(-0.0336422)
    assert report["num_points"] == 11384 and len(report["images"]) == 12
    for im in report["images"]:
        d_min, d_max = im["depth_range"]
        assert 0 < d_min < d_max and im["depth_range_origin"] == "points"
        assert len(im["sources"]) == 4 and im["name"] not in [s["name"] for s in im["sources"]]
        assert all(s["score"] > 0 for s in im["sources"])
    assert report["num_errors"] == 0


def test_lund_door_against_pycolmap(shared_data, capsys):
    pycolmap = pytest.importorskip("pycolmap")
    sparse = shared_data / "lund_door" / "colmap_ground_truth"
    code, out, err = run_main(["inspect", str(sparse), "--json"], capsys)
    assert code == 0, err
    report = json.loads(out)
    rec = pycolmap.Reconstruction(str(sparse))
    for im in report["images"]:
        image = rec.images[im["id"]]
        pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        ids = [p.point3D_id for p in image.points2D if p.has_point3D()]
        assert im["num_observations"] == len(ids)
        unique = sorted(set(ids))
        assert im["num_points3D"] == len(unique)
        X = np.array([rec.points3D[i].xyz for i in unique])
        z = (X @ pose.rotation.matrix().T + pose.translation)[:, 2]
        z = z[z > 0]
        # rtol: the text model's quaternions have norms 1 +- 5e-7, which the two readers' rotations
        # absorb slightly differently
        np.testing.assert_allclose(im["depth_range"], [0.75 * np.percentile(z, 1), 1.25 * np.percentile(z, 99)], rtol=1e-6)
    # the first view's scores and sources, brute force from pycolmap's centres and points
    first = report["images"][0]
    ids = [im["id"] for im in report["images"]]
    seen = {i: {p.point3D_id for p in rec.images[i].points2D if p.has_point3D()} for i in ids}
    shared = sorted(set().union(*seen.values()))
    index = {pid: k for k, pid in enumerate(shared)}
    points = [list(rec.points3D[pid].xyz) for pid in shared]
    centers = [list(rec.images[i].projection_center()) for i in ids]
    obs = [[index[p] for p in seen[i]] for i in ids]
    row = brute_force_scores(centers, points, obs, rows=[0])[0]
    order = sorted(range(1, len(ids)), key=lambda j: -row[j])[:4]
    assert [s["id"] for s in first["sources"]] == [ids[j] for j in order]
    np.testing.assert_allclose([s["score"] for s in first["sources"]], row[order], rtol=1e-5)
