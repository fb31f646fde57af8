"""Real StreetLearn data behind the city interface (docs/reference.md, City navigation).

StreetLearn (Mirowski et al. 2019) ships each area as a LevelDB: key = pano id, value = a
``streetlearn.Pano`` protocol buffer (id, lat/lng ``coords``, ``heading_deg``, the JPEG
``compressed_image`` of an equirectangular panorama, ``neighbor`` list); the key
``panos_connectivity`` holds a ``StreetLearnGraph`` whose ``connection`` entries list
each pano's neighbour ids. The data is released on request only; with it,

    city, views = read_streetlearn("/data/streetlearn/manhattan_16", source="<pano id>")
    env = StreetNavEnv(city, 8, views=views)

runs the same MDP on the real imagery. Coordinates become metres east / north of the
area's mean position (an equirectangular projection, exact enough at city scale). The
middle column of a stored panorama is taken to look along its ``heading_deg``. The first
read resamples every panorama onto the renderer's cylindrical grid (so real and procedural
views have the same geometry) into a ``.npy`` file beside the LevelDB, which any number of
processes then map; LevelDB itself admits one process at a time. The few protobuf fields
needed are decoded here (the wire format is stable and public), so neither ``protobuf`` nor
StreetLearn's compiled ``.proto`` is needed; LevelDB is read with ``plyvel``
(``pip install vep-torchrl[streetlearn]``).
"""

from __future__ import annotations

import io
import math
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .city import DEFAULT_DISPLACEMENT, City, _pick_source
from .render import PanoramaSource

__all__ = ["StreetLearnPanoramas", "decode_graph", "decode_pano", "read_streetlearn"]

CONNECTIVITY_KEY = b"panos_connectivity"
EARTH_RADIUS = 6_371_000.0


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        byte = buf[pos]
        pos += 1
        out |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return out, pos
        shift += 7


def _fields(buf: bytes) -> Iterator[tuple[int, Any]]:
    """(field number, value) of a protobuf message: ints, doubles, floats or raw bytes."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = struct.unpack_from("<d", buf, pos)[0], pos + 8
        elif wire == 2:
            size, pos = _varint(buf, pos)
            value, pos = buf[pos : pos + size], pos + size
        elif wire == 5:
            value, pos = struct.unpack_from("<f", buf, pos)[0], pos + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire} (field {number}): not a StreetLearn record.")
        yield number, value


def _latlng(buf: bytes) -> tuple[float, float]:
    f = dict(_fields(buf))
    return float(f.get(1, 0.0)), float(f.get(2, 0.0))


def decode_pano(buf: bytes) -> dict[str, Any]:
    """The fields of a ``streetlearn.Pano`` the engine uses: ``id``, ``lat``, ``lng``,
    ``heading_deg``, ``image`` (JPEG bytes) and ``neighbors`` (ids)."""
    pano: dict[str, Any] = {"neighbors": [], "heading_deg": 0.0, "image": b""}
    for number, value in _fields(buf):
        if number == 1:
            pano["id"] = bytes(value).decode()
        elif number == 9:
            pano["lat"], pano["lng"] = _latlng(value)
        elif number == 13:
            pano["heading_deg"] = float(value)
        elif number == 16:
            pano["image"] = bytes(value)
        elif number == 17:
            pano["neighbors"].append(bytes(dict(_fields(value))[1]).decode())
    if "id" not in pano or "lat" not in pano:
        raise ValueError("a StreetLearn Pano record without an id or coords.")
    return pano


def decode_graph(buf: bytes) -> dict[str, list[str]]:
    """``StreetLearnGraph.connection``: pano id -> neighbour ids."""
    graph: dict[str, list[str]] = {}
    for number, value in _fields(buf):
        if number == 3:
            pid, nbrs = None, []
            for n, v in _fields(value):
                if n == 1:
                    pid = bytes(v).decode()
                elif n == 3:
                    nbrs.append(bytes(v).decode())
            if pid is not None:
                graph[pid] = nbrs
    return graph


def _open(path: str | Path):
    try:
        import plyvel
    except ImportError as err:
        raise ImportError("reading StreetLearn data needs plyvel: pip install 'vep-torchrl[streetlearn]'.") from err
    if not Path(path).is_dir():
        raise FileNotFoundError(f"{path} is not a LevelDB folder (StreetLearn ships one per area).")
    return plyvel.DB(str(path), create_if_missing=False)


class StreetLearnPanoramas(PanoramaSource):
    """Views from a StreetLearn area's panoramas, resampled once onto the renderer's
    cylindrical grid into ``panoramas.npy`` (uint8 ``[N, 3, height, pano_width]``) and read
    memory-mapped: LevelDB admits one process at a time, a memmap any number of collector
    workers."""

    def __init__(self, city: City, file: str | Path, **kwargs):
        super().__init__(city, **kwargs)
        self.file = Path(file)
        self._panos = np.load(self.file, mmap_mode="r")
        expected = (len(city), 3, self.height, self.pano_width)
        if self._panos.shape != expected:
            raise ValueError(f"{self.file} holds panoramas of shape {self._panos.shape}, not {expected}: delete it to rebuild.")

    def columns(self, node: int, cols: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(self._panos[node][:, :, cols])

    def __getstate__(self) -> dict:  # collector workers map the file themselves
        return {**self.__dict__, "_panos": None}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._panos = np.load(self.file, mmap_mode="r")


def _resample(jpeg: bytes, heading_deg: float, source: PanoramaSource) -> np.ndarray:
    """An equirectangular JPEG on the cylindrical grid of ``source``: column c looks along
    c * 360 / W, the image's middle column along ``heading_deg``."""
    from PIL import Image

    w = source.pano_width
    # area-average down to the grid first: StreetLearn images are far larger
    image = np.asarray(Image.open(io.BytesIO(jpeg)).convert("RGB").resize((w, w // 2), Image.BOX))
    shift = round(heading_deg * w / 360.0)
    cols = (np.arange(w) - shift + w // 2) % w
    rows = np.clip(((0.5 - np.arctan(source.row_slope) / np.pi) * image.shape[0]).astype(np.int64), 0, image.shape[0] - 1)
    return image[rows][:, cols].transpose(2, 0, 1)


def _convert(db, city: City, headings: np.ndarray, file: Path, grid: PanoramaSource) -> None:
    from tqdm import tqdm

    tmp = file.with_suffix(".tmp.npy")
    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(len(city), 3, grid.height, grid.pano_width))
    for i, pid in enumerate(tqdm(city.ids, desc=f"panoramas of {city.name}", unit="pano")):
        jpeg = decode_pano(db.get(pid.encode()))["image"]
        if not jpeg:
            raise ValueError(f"pano {pid!r} has no compressed_image: this LevelDB holds no imagery.")
        out[i] = _resample(jpeg, headings[i], grid)
    out.flush()
    del out
    tmp.replace(file)  # atomic: a half-written file is never taken for a finished one


def read_streetlearn(
    path: str | Path,
    *,
    name: str | None = None,
    source: str | None = None,
    displacement: tuple[float, float] = DEFAULT_DISPLACEMENT,
    panoramas: str | Path | None = None,
    **view_kwargs,
) -> tuple[City, StreetLearnPanoramas]:
    """A :class:`City` and its panoramas from a StreetLearn LevelDB.

    ``source`` is the task's source pano id (default: chosen as for procedural cities, so
    that ``source + displacement`` lands on a pano near the middle of the area); the goal
    is the pano nearest ``source + displacement``. The panoramas are resampled once into
    ``panoramas`` (default ``<path>_panoramas.npy``, beside the LevelDB) and reused.
    ``view_kwargs`` reach :class:`PanoramaSource` (``width``, ``height``, ``pano_width``).
    """
    db = _open(path)
    try:
        connectivity = db.get(CONNECTIVITY_KEY)
        panos = {}
        for key, value in db:
            if key != CONNECTIVITY_KEY:
                pano = decode_pano(value)
                pano.pop("image")
                panos[pano["id"]] = pano
        if not panos:
            raise ValueError(f"{path} holds no Pano records.")
        city, headings = _city(path, name, panos, connectivity, source, displacement)
        file = Path(panoramas) if panoramas is not None else Path(f"{Path(path).as_posix().rstrip('/')}_panoramas.npy")
        if not file.exists():
            _convert(db, city, headings, file, PanoramaSource(city, **view_kwargs))
    finally:
        db.close()
    return city, StreetLearnPanoramas(city, file, **view_kwargs)


def _city(path, name, panos, connectivity, source, displacement) -> tuple[City, np.ndarray]:
    graph = decode_graph(connectivity) if connectivity is not None else {p["id"]: p["neighbors"] for p in panos.values()}
    ids = sorted(panos)
    index = {pid: i for i, pid in enumerate(ids)}
    edges: list[set[int]] = [set() for _ in ids]
    for pid, nbrs in graph.items():
        for other in nbrs:
            if pid in index and other in index and other != pid:  # links to panos outside the area are dropped
                edges[index[pid]].add(index[other])
                edges[index[other]].add(index[pid])
    lat = np.asarray([panos[p]["lat"] for p in ids])
    lng = np.asarray([panos[p]["lng"] for p in ids])
    lat0 = math.radians(float(lat.mean()))
    xy = np.stack([np.radians(lng - lng.mean()) * math.cos(lat0), np.radians(lat - lat.mean())], -1) * EARTH_RADIUS
    headings = np.asarray([panos[p]["heading_deg"] for p in ids]) % 360.0
    city = City(name or Path(path).name, ids, xy, headings, [np.asarray(sorted(e), dtype=np.int64) for e in edges])
    if source is None:
        start = _pick_source(city, np.asarray(displacement, dtype=np.float64))
    elif source in index:
        start = index[source]
    else:
        raise KeyError(f"source pano {source!r} is not in {path}.")
    return city.with_task(start, displacement), headings
