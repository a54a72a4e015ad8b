"""COLMAP sparse models as training pairs: ``python -m lmc_kornia.prepare source=colmap``.

The model (``.bin`` or ``.txt``) becomes a :class:`~lmc_kornia.data.datasets.scenes.Scene`, whose
pairs are selected by covisibility first (``selection.overlap``) and then as in
:mod:`lmc_kornia.data.datasets.scenes`. Distorted pinhole cameras are undistorted at the keypoints;
fisheye models are refused. The reader is written here so that the core install needs no compiled
package (``pycolmap`` is used when installed); :func:`write_model` writes both formats.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from lmc_kornia.data.datasets.scenes import Scene, ScenesSource

#: COLMAP camera models: id -> (name, number of parameters)
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
}
_MODEL_IDS = {name: i for i, (name, _) in CAMERA_MODELS.items()}
_PARAM_COUNTS = dict(CAMERA_MODELS.values())
#: the models :meth:`Camera.pinhole` maps to K and OpenCV distortion coefficients
_PINHOLE_MODELS = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "PINHOLE", "OPENCV", "FULL_OPENCV")


@dataclass
class Camera:
    """A COLMAP camera: ``model`` name, image ``width``/``height`` and its ``params``."""

    model: str
    width: int
    height: int
    params: np.ndarray

    def pinhole(self) -> tuple[np.ndarray, np.ndarray]:
        """``K`` (3, 3) and OpenCV distortion coefficients (empty when there are none).

        Raises:
            ValueError: for fisheye and FOV models.
        """
        p = np.asarray(self.params, dtype=np.float64)
        m = self.model
        if m in _PINHOLE_MODELS and len(p) != _PARAM_COUNTS[m]:
            raise ValueError(f"COLMAP camera model {m} has {_PARAM_COUNTS[m]} parameters, got {len(p)}")
        if m in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            f, cx, cy = p[:3]
            fx = fy = f
            dist = [] if m == "SIMPLE_PINHOLE" else [p[3], p[4] if m == "RADIAL" else 0.0, 0.0, 0.0]
        elif m in ("PINHOLE", "OPENCV", "FULL_OPENCV"):
            fx, fy, cx, cy = p[:4]
            dist = list(p[4:])  # OPENCV: k1 k2 p1 p2; FULL_OPENCV: k1 k2 p1 p2 k3 k4 k5 k6 (OpenCV's order)
        else:
            raise ValueError(
                f"COLMAP camera model {m} is not supported: undistort the images first "
                "(colmap image_undistorter writes PINHOLE cameras)"
            )
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return K, np.asarray(dist, dtype=np.float64)


@dataclass
class Image:
    """A registered COLMAP image: quaternion ``qvec`` (w, x, y, z) and ``tvec`` of world-to-camera."""

    name: str
    camera_id: int
    qvec: np.ndarray
    tvec: np.ndarray
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def T_cw(self) -> np.ndarray:
        """The (4, 4) world-to-camera pose."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = qvec_to_rotation(self.qvec), self.tvec
        return T


@dataclass
class Model:
    """A COLMAP sparse model: cameras and images by id, and the number of 3-D points."""

    cameras: dict[int, Camera]
    images: dict[int, Image]
    num_points3D: int = 0


def qvec_to_rotation(q: Sequence[float]) -> np.ndarray:
    """The rotation matrix of a unit quaternion ``(w, x, y, z)`` (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_qvec(R: np.ndarray) -> np.ndarray:
    """A unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def _lines(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]


def _read_text(folder: Path) -> Model:
    cameras = {}
    for line in _lines(folder / "cameras.txt"):
        p = line.split()
        cameras[int(p[0])] = Camera(p[1], int(p[2]), int(p[3]), np.array(p[4:], dtype=np.float64))
    images = {}
    rows = _lines_keep_empty(folder / "images.txt")
    for head, pts in zip(rows[0::2], rows[1::2], strict=False):
        p = head.split()
        xy = np.array(pts.split(), dtype=np.float64).reshape(-1, 3)
        images[int(p[0])] = Image(
            " ".join(p[9:]),
            int(p[8]),
            np.array(p[1:5], float),
            np.array(p[5:8], float),
            xy[:, :2],
            xy[:, 2].astype(np.int64),
        )
    n_points = len(_lines(folder / "points3D.txt")) if (folder / "points3D.txt").is_file() else 0
    return Model(cameras, images, n_points)


def _lines_keep_empty(path: Path) -> list[str]:
    """images.txt lines without comments; an image without points has an empty second line."""
    return [line for line in path.read_text().splitlines() if not line.startswith("#")]


def _unpack(f: BinaryIO, fmt: str) -> tuple:
    size = struct.calcsize("<" + fmt)
    data = f.read(size)
    if len(data) != size:
        raise ValueError(f"{getattr(f, 'name', 'file')}: truncated COLMAP binary file")
    return struct.unpack("<" + fmt, data)


def _read_binary(folder: Path) -> Model:
    cameras = {}
    with open(folder / "cameras.bin", "rb") as f:
        for _ in range(_unpack(f, "Q")[0]):
            cam_id, model_id, w, h = _unpack(f, "iiQQ")
            if model_id not in CAMERA_MODELS:
                raise ValueError(f"{folder / 'cameras.bin'}: unknown camera model id {model_id}")
            name, n = CAMERA_MODELS[model_id]
            cameras[cam_id] = Camera(name, w, h, np.array(_unpack(f, "d" * n)))
    images = {}
    with open(folder / "images.bin", "rb") as f:
        for _ in range(_unpack(f, "Q")[0]):
            vals = _unpack(f, "idddddddi")
            name = b""
            while (c := f.read(1)) not in (b"\x00", b""):
                name += c
            n = _unpack(f, "Q")[0]
            pts = np.array(_unpack(f, "ddq" * n), dtype=np.float64).reshape(-1, 3) if n else np.zeros((0, 3))
            images[vals[0]] = Image(
                name.decode(),
                vals[8],
                np.array(vals[1:5]),
                np.array(vals[5:8]),
                pts[:, :2],
                pts[:, 2].astype(np.int64),
            )
    n_points = 0
    if (folder / "points3D.bin").is_file():
        with open(folder / "points3D.bin", "rb") as f:
            n_points = _unpack(f, "Q")[0]
    return Model(cameras, images, n_points)


def _read_pycolmap(folder: Path) -> Model:
    import pycolmap

    rec = pycolmap.Reconstruction(str(folder))
    cameras = {
        cid: Camera(c.model.name, int(c.width), int(c.height), np.asarray(c.params, dtype=np.float64))
        for cid, c in rec.cameras.items()
    }
    images = {}
    for iid, im in rec.images.items():
        pose = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        x, y, z, w = np.asarray(pose.rotation.quat, dtype=np.float64)
        xys = np.array([p.xy for p in im.points2D], dtype=np.float64).reshape(-1, 2)
        ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in im.points2D], dtype=np.int64)
        images[iid] = Image(
            im.name, int(im.camera_id), np.array([w, x, y, z]), np.asarray(pose.translation), xys, ids
        )
    return Model(cameras, images, len(rec.points3D))


def read_model(folder: str | Path, backend: str = "auto") -> Model:
    """Read a COLMAP sparse model folder (``.bin`` preferred over ``.txt`` when both are there).

    Args:
        backend: ``"auto"`` (pycolmap when installed, else ours), ``"pycolmap"`` or ``"python"``.

    Raises:
        FileNotFoundError: no model files in the folder; ValueError: a malformed file.
    """
    folder = Path(folder)
    has_bin = all((folder / f"{n}.bin").is_file() for n in ("cameras", "images"))
    has_txt = all((folder / f"{n}.txt").is_file() for n in ("cameras", "images"))
    if not (has_bin or has_txt):
        raise FileNotFoundError(
            f"{folder}: no COLMAP model (cameras.bin/images.bin or cameras.txt/images.txt)"
        )
    if backend not in ("auto", "pycolmap", "python"):
        raise ValueError(f"backend must be auto|pycolmap|python, got {backend!r}")
    if backend == "pycolmap" or backend == "auto":
        try:
            return _read_pycolmap(folder)
        except ImportError:
            if backend == "pycolmap":
                raise ImportError(
                    "backend='pycolmap' needs pycolmap (pip install lmc_kornia[colmap])"
                ) from None
    try:
        return _read_binary(folder) if has_bin else _read_text(folder)
    except (ValueError, IndexError, struct.error) as err:
        raise ValueError(f"{folder}: malformed COLMAP model ({err})") from err


def _tracks(model: Model) -> dict[int, list[tuple[int, int]]]:
    """Every 3-D point id the images observe, with its track ``[(image_id, point2D_idx), ...]``."""
    tracks: dict[int, list[tuple[int, int]]] = {}
    for iid, im in model.images.items():
        for j, pid in enumerate(np.asarray(im.point3D_ids, dtype=np.int64)):
            if pid >= 0:
                tracks.setdefault(int(pid), []).append((iid, j))
    return dict(sorted(tracks.items()))


def write_model(model: Model, folder: str | Path, binary: bool = True) -> Path:
    """Write ``model`` as a COLMAP model. ``points3D`` holds every point the images observe with
    its track (position, colour and error zero: the model does not keep them), so that COLMAP and
    pycolmap read the same covisibility."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tracks = _tracks(model)
    if binary:
        with open(folder / "cameras.bin", "wb") as f:
            f.write(struct.pack("<Q", len(model.cameras)))
            for cid, c in model.cameras.items():
                f.write(struct.pack("<iiQQ", cid, _MODEL_IDS[c.model], c.width, c.height))
                f.write(struct.pack("<" + "d" * len(c.params), *c.params))
        with open(folder / "images.bin", "wb") as f:
            f.write(struct.pack("<Q", len(model.images)))
            for iid, im in model.images.items():
                f.write(struct.pack("<idddddddi", iid, *im.qvec, *im.tvec, im.camera_id))
                f.write(im.name.encode() + b"\x00")
                f.write(struct.pack("<Q", len(im.xys)))
                for (x, y), pid in zip(im.xys, im.point3D_ids, strict=True):
                    f.write(struct.pack("<ddq", x, y, int(pid)))
        with open(folder / "points3D.bin", "wb") as f:
            f.write(struct.pack("<Q", len(tracks)))
            for pid, track in tracks.items():
                f.write(struct.pack("<QdddBBBdQ", pid, 0.0, 0.0, 0.0, 0, 0, 0, 0.0, len(track)))
                for iid, j in track:
                    f.write(struct.pack("<ii", iid, j))
    else:
        lines = [
            f"{cid} {c.model} {c.width} {c.height} " + " ".join(f"{v:.17g}" for v in c.params)
            for cid, c in model.cameras.items()
        ]
        (folder / "cameras.txt").write_text(
            "# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n" + "\n".join(lines) + "\n"
        )
        out = [
            "# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
            "# POINTS2D[] as (X, Y, POINT3D_ID)",
        ]
        for iid, im in model.images.items():
            out.append(
                " ".join([str(iid), *(f"{v:.17g}" for v in (*im.qvec, *im.tvec)), str(im.camera_id), im.name])
            )
            out.append(
                " ".join(
                    f"{x:.17g} {y:.17g} {int(p)}" for (x, y), p in zip(im.xys, im.point3D_ids, strict=True)
                )
            )
        (folder / "images.txt").write_text("\n".join(out) + "\n")
        pts = [
            f"{pid} 0 0 0 0 0 0 0 " + " ".join(f"{iid} {j}" for iid, j in track)
            for pid, track in tracks.items()
        ]
        (folder / "points3D.txt").write_text(
            "# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
            + "".join(f"{x}\n" for x in pts)
        )
    return folder


def model_to_scene(model: Model, image_dir: str | Path, name: str) -> Scene:
    """A :class:`Scene` of the model's registered images (in name order) with their 3-D point ids."""
    image_dir = Path(image_dir)
    K, T, dist, points = {}, {}, {}, {}
    for im in sorted(model.images.values(), key=lambda i: i.name):
        if im.camera_id not in model.cameras:
            raise ValueError(f"COLMAP image {im.name} refers to camera {im.camera_id}, which the model lacks")
        K[im.name], dist[im.name] = model.cameras[im.camera_id].pinhole()
        T[im.name] = im.T_cw()
        points[im.name] = np.unique(im.point3D_ids[im.point3D_ids >= 0])
        if not (image_dir / im.name).is_file():
            raise FileNotFoundError(f"COLMAP image {im.name} not found in {image_dir}")
    has_points = any(len(p) for p in points.values())
    return Scene(name, image_dir, sorted(K), K, T, dist, points if has_points else {})


class ColmapSource(ScenesSource):
    """``prepare source=colmap``: one COLMAP model and its image folder (see the module docstring).

    Args:
        sparse: the sparse model folder (e.g. ``sparse/0``); images: the image folder;
        name: the scene's name in pair names (default: the image folder's parent's name);
        backend: of :func:`read_model`; the rest as :class:`~lmc_kornia.data.datasets.scenes.ScenesSource`.
    """

    name = "colmap"

    def __init__(
        self,
        sparse: str,
        images: str,
        scene_name: str | None = None,
        backend: str = "auto",
        selection: dict[str, Any] | None = None,
        label_threshold_px: float = 5.0,
        chunk: int = 16,
    ) -> None:
        if not sparse or not images:
            raise ValueError("source=colmap needs sparse=<sparse model folder> and images=<image folder>")
        super().__init__(str(sparse), selection=selection, label_threshold_px=label_threshold_px, chunk=chunk)
        self.model_dir, self.image_dir = Path(sparse), Path(images)
        self.scene_name = scene_name or self.image_dir.resolve().parent.name
        self.backend = backend

    def load_scenes(self) -> list[Scene]:
        return [model_to_scene(read_model(self.model_dir, self.backend), self.image_dir, self.scene_name)]
