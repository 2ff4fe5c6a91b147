"""Scene I/O: COLMAP sparse models and dense maps, MVSNet scenes, PFM, PLY, images.

Every reader raises :class:`~ibmvs.errors.InputError` / :class:`~ibmvs.errors.FormatError`
(one line naming the file and the problem) for bad input; every writer writes atomically.
"""
from ibmvs.io.atomic import atomic_open, atomic_write_bytes, atomic_write_text
from ibmvs.io.colmap import (
    CAMERA_MODEL_NAMES,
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
    write_cameras_bin,
    write_cameras_txt,
    write_images_bin,
    write_images_txt,
    write_model,
    write_points3D_bin,
    write_points3D_txt,
)
from ibmvs.io.dense import read_dense_map, write_dense_map
from ibmvs.io.images import image_size, load_image, resolve_image_path
from ibmvs.io.mvsnet import read_cam_txt, read_pair_txt, write_cam_txt, write_pair_txt
from ibmvs.io.pfm import read_pfm, write_pfm
from ibmvs.io.ply import read_point_cloud, read_vis, write_point_cloud, write_vis

__all__ = [
    "CAMERA_MODELS",
    "CAMERA_MODEL_NAMES",
    "INVALID_POINT3D_ID",
    "Camera",
    "Image",
    "Point3D",
    "SparseModel",
    "atomic_open",
    "atomic_write_bytes",
    "atomic_write_text",
    "find_model_dir",
    "image_size",
    "load_image",
    "read_cam_txt",
    "read_cameras_bin",
    "read_cameras_txt",
    "read_dense_map",
    "read_images_bin",
    "read_images_txt",
    "read_model",
    "read_pair_txt",
    "read_pfm",
    "read_point_cloud",
    "read_points3D_bin",
    "read_points3D_txt",
    "read_vis",
    "resolve_image_path",
    "validate_model",
    "write_cam_txt",
    "write_cameras_bin",
    "write_cameras_txt",
    "write_dense_map",
    "write_images_bin",
    "write_images_txt",
    "write_model",
    "write_pair_txt",
    "write_pfm",
    "write_point_cloud",
    "write_points3D_bin",
    "write_points3D_txt",
    "write_vis",
]
