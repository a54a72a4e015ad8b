"""UA-DETRAC annotations and the paper's dynamic-scene labels.

One XML per sequence (``MVI_xxxxx*.xml``): ``<ignored_region>`` boxes, then ``<frame num=N>``
with ``<target id=K><box left top width height/>``; ``id`` is the vehicle, constant across
frames. A match between frame a and frame b is labelled as in the paper:

- ``+1``: both ends inside boxes of the same vehicle;
- ``−1``: it joins two different vehicles, or a vehicle and the background;
- ``0`` (ignored): background to background, or either end in an ignored region.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lmc_kornia.data.datasets.sources import putative_record, single
from lmc_kornia.twoview.io import read_gray


@dataclass
class DetracSequence:
    """Boxes of one annotated sequence: ``frames[num] = (ids (K,), boxes (K, 4) as x0, y0, x1, y1)``."""

    name: str
    frames: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    ignored: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))


def _box(el: ET.Element) -> list[float]:
    left, top = float(el.attrib["left"]), float(el.attrib["top"])
    return [left, top, left + float(el.attrib["width"]), top + float(el.attrib["height"])]


def read_detrac_xml(path: str | Path) -> DetracSequence:
    """Parse a DETRAC XML annotation file.

    Raises:
        ValueError: naming the file when it is not a DETRAC sequence annotation.
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise ValueError(f"{path}: not a valid XML file ({err})") from err
    if root.tag != "sequence":
        raise ValueError(f"{path}: expected a <sequence> root element, got <{root.tag}>")
    seq = DetracSequence(name=root.attrib.get("name", path.stem))
    ign = root.find("ignored_region")
    if ign is not None:
        seq.ignored = np.array([_box(b) for b in ign.findall("box")], dtype=np.float64).reshape(-1, 4)
    for frame in root.findall("frame"):
        ids, boxes = [], []
        for target in frame.iter("target"):
            box = target.find("box")
            if box is None:
                raise ValueError(
                    f"{path}: frame {frame.attrib.get('num')} target {target.attrib.get('id')} has no <box>"
                )
            ids.append(int(target.attrib["id"]))
            boxes.append(_box(box))
        seq.frames[int(frame.attrib["num"])] = (np.array(ids, dtype=np.int64), np.array(boxes).reshape(-1, 4))
    return seq


def _inside(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """``(n, K)`` bool: point i lies in box k (edges included)."""
    x, y = points[:, None, 0], points[:, None, 1]
    return np.asarray(
        (x >= boxes[None, :, 0])
        & (x <= boxes[None, :, 2])
        & (y >= boxes[None, :, 1])
        & (y <= boxes[None, :, 3]),
        dtype=bool,
    )


def _owner(points: np.ndarray, ids: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Vehicle id owning each point ``(n, 2)`` (−1: background); the smallest box wins on overlap."""
    if len(boxes) == 0:
        return np.full(len(points), -1, dtype=np.int64)
    inside = _inside(points, boxes)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    best = np.where(inside, area[None], np.inf).argmin(1)
    return np.where(inside.any(1), ids[best], -1)


def _in_any(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    if len(boxes) == 0:
        return np.zeros(len(points), dtype=bool)
    return np.asarray(_inside(points, boxes).any(1), dtype=bool)


def detrac_labels(seq: DetracSequence, frame0: int, frame1: int, pixels: np.ndarray) -> np.ndarray:
    """Labels ``(n,)`` in {+1, −1, 0} of matches ``pixels`` ``(n, 4)`` from frame0 to frame1.

    Raises:
        KeyError: when a frame has no annotation in the sequence.
    """
    for f in (frame0, frame1):
        if f not in seq.frames:
            raise KeyError(f"sequence {seq.name}: frame {f} is not annotated")
    o0 = _owner(pixels[:, :2], *seq.frames[frame0])
    o1 = _owner(pixels[:, 2:], *seq.frames[frame1])
    labels = np.where((o0 >= 0) & (o0 == o1), 1.0, -1.0)
    labels[(o0 < 0) & (o1 < 0)] = 0.0
    labels[_in_any(pixels[:, :2], seq.ignored) | _in_any(pixels[:, 2:], seq.ignored)] = 0.0
    return labels


class DetracSource:
    """``prepare source=detrac``: frame pairs ``gap`` apart of UA-DETRAC sequences.

    Args:
        root: folder with the sequence folders ``MVI_xxxxx/img00001.jpg ...``.
        annotations: folder searched for one XML per sequence (``MVI_xxxxx*.xml``; default root).
        sequences: only these sequences (None: every annotated one).
        gap: frames between the two images of a pair (>= 1).
    """

    name = "detrac"
    normalization = "image"

    def __init__(
        self, root: str, annotations: str | None = None, sequences: list[str] | None = None, gap: int = 1
    ) -> None:
        if root is None:
            raise ValueError("source=detrac needs root=<folder of the MVI_xxxxx sequence folders>")
        if int(gap) < 1:
            raise ValueError(f"gap must be >= 1 (frames between the two images of a pair), got {gap}")
        self.root, self.annotations = Path(root), Path(annotations or root)
        self.sequences, self.gap = (list(sequences) if sequences else None), int(gap)

    def settings(self) -> dict[str, Any]:
        return {"gap": self.gap}

    def jobs(self) -> Iterator[dict[str, Any]]:
        """One job per frame pair, for every annotated sequence under ``root``."""
        if not self.root.is_dir():
            raise FileNotFoundError(f"DETRAC root folder not found: {self.root}")
        seq_dirs = sorted({p.parent for p in self.root.rglob("img*.jpg")})
        xmls = sorted(self.annotations.rglob("*.xml"))
        for seq_dir in seq_dirs:
            # MVI_20011/ pairs with MVI_20011.xml or MVI_20011_v3.xml; a folder holding one XML uses it
            local = sorted(seq_dir.glob("*.xml"))
            xml = next(
                (x for x in xmls if x.stem == seq_dir.name or x.stem.startswith(seq_dir.name + "_")), None
            )
            xml = xml or (local[0] if len(local) == 1 else None)
            if xml is None:
                raise FileNotFoundError(
                    f"no annotation XML for sequence folder {seq_dir} under {self.annotations}"
                )
            name = read_detrac_xml(xml).name
            if self.sequences and name not in set(self.sequences):
                continue
            frames = sorted(int(p.stem[3:]) for p in seq_dir.glob("img*.jpg"))
            have = set(frames)
            for f0 in frames:
                f1 = f0 + self.gap
                if f1 in have:
                    yield {
                        "names": [f"{name}_{f0:05d}_{f1:05d}"],
                        "xml": str(xml),
                        "img0": str(seq_dir / f"img{f0:05d}.jpg"),
                        "img1": str(seq_dir / f"img{f1:05d}.jpg"),
                        "frame0": f0,
                        "frame1": f1,
                    }

    def compute(self, job: dict[str, Any], features: dict[str, Any]) -> list:
        data = putative_record(read_gray(job["img0"]), read_gray(job["img1"]), features)
        seq = _SEQUENCES.get(job["xml"]) or _SEQUENCES.setdefault(job["xml"], read_detrac_xml(job["xml"]))
        data["labels"] = detrac_labels(seq, job["frame0"], job["frame1"], data["pixels"].astype(np.float64))
        data.update(image0=job["img0"], image1=job["img1"])
        return single(job["names"][0], data)


#: annotations already read in this (worker) process, by XML path
_SEQUENCES: dict[str, DetracSequence] = {}
