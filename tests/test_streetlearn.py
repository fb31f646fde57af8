"""Real StreetLearn data: a tiny LevelDB of Pano protos written here, read back as a city."""

from __future__ import annotations

import io
import math
import struct

import numpy as np
import pytest
from torchrl.envs.utils import check_env_specs

plyvel = pytest.importorskip("plyvel")
Image = pytest.importorskip("PIL.Image")

from vep_torchrl.envs.street_nav import StreetNav, StreetNavEnv  # noqa: E402
from vep_torchrl.envs.street_nav.streetlearn import decode_pano, read_streetlearn  # noqa: E402

# an independent protobuf encoder, the wire format written out by hand


def varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def field(number: int, value) -> bytes:
    if isinstance(value, float):
        return varint(number << 3 | 1) + struct.pack("<d", value)
    if isinstance(value, str):
        value = value.encode()
    return varint(number << 3 | 2) + varint(len(value)) + value


def latlng(lat: float, lng: float) -> bytes:
    return field(1, lat) + field(2, lng)


COLOURS = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]], dtype=np.uint8)


def equirect(heading_deg: float, width: int = 720) -> bytes:
    """An equirectangular JPEG whose colour names the compass quadrant each column looks at
    (red 0-90, green 90-180, blue 180-270, white 270-360) given the pano's heading."""
    cols = np.arange(width)
    bearing = (heading_deg + (cols + 0.5) / width * 360.0 - 180.0) % 360.0
    row = COLOURS[(bearing // 90).astype(int)]
    image = np.broadcast_to(row[None], (width // 2, width, 3))
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


# five panos 10 m apart going north from (40.7, -74.0), a sixth 10 m east of the second
LAT0, LNG0 = 40.7, -74.0
DLAT = 10.0 / 6_371_000.0 * 180.0 / math.pi
DLNG = DLAT / math.cos(math.radians(LAT0))
PANOS = {f"p{i}": (LAT0 + i * DLAT, LNG0) for i in range(5)} | {"east": (LAT0 + DLAT, LNG0 + DLNG)}
LINKS = {"p0": ["p1"], "p1": ["p0", "p2", "east"], "p2": ["p1", "p3"], "p3": ["p2", "p4"], "p4": ["p3", "elsewhere"], "east": ["p1"]}
HEADINGS = {"p0": 0.0, "p1": 90.0, "p2": 200.0, "p3": 33.0, "p4": 310.0, "east": 120.0}


@pytest.fixture(scope="module")
def leveldb(tmp_path_factory):
    path = tmp_path_factory.mktemp("sl") / "tiny_area"
    db = plyvel.DB(str(path), create_if_missing=True)
    for pid, (lat, lng) in PANOS.items():
        record = (field(1, pid) + field(3, "Broad St") + field(9, latlng(lat, lng)) + field(13, HEADINGS[pid])
                  + field(16, equirect(HEADINGS[pid])) + b"".join(field(17, field(1, n)) for n in LINKS[pid]))
        db.put(pid.encode(), record)
    graph = b"".join(field(3, field(1, pid) + b"".join(field(3, n) for n in nbrs)) for pid, nbrs in LINKS.items())
    db.put(b"panos_connectivity", field(1, latlng(LAT0, LNG0)) + graph)
    db.close()
    return path


def test_pano_records_decode():
    pano = decode_pano(field(1, "x") + field(9, latlng(1.5, -2.25)) + field(13, 42.0) + field(17, field(1, "y") + field(2, latlng(0.0, 0.0))))
    assert (pano["id"], pano["lat"], pano["lng"], pano["heading_deg"], pano["neighbors"]) == ("x", 1.5, -2.25, 42.0, ["y"])
    with pytest.raises(ValueError, match="without an id"):
        decode_pano(field(13, 1.0))


def test_a_streetlearn_leveldb_reads_as_a_city(leveldb):
    city, views = read_streetlearn(leveldb, source="p0", displacement=(0.0, 40.0), cache=4)
    assert city.name == "tiny_area" and city.ids == sorted(PANOS)
    index = {pid: i for i, pid in enumerate(city.ids)}
    assert city.ids[city.source] == "p0" and city.ids[city.goal] == "p4"
    for pid, nbrs in LINKS.items():  # symmetric, links out of the area dropped
        assert sorted(city.ids[j] for j in city.neighbors[index[pid]]) == sorted(n for n in nbrs if n in PANOS)
    north = city.xy[index["p4"]] - city.xy[index["p0"]]
    east = city.xy[index["east"]] - city.xy[index["p1"]]
    assert np.allclose(north, (0.0, 40.0), atol=0.05) and np.allclose(east, (10.0, 0.0), atol=0.05)
    import pickle

    again = pickle.loads(pickle.dumps(views))  # as collector workers get it: the memmap reopened
    assert np.array_equal(again.view(index["p2"], 130.0), views.view(index["p2"], 130.0))
    assert (leveldb.parent / "tiny_area_panoramas.npy").exists()
    for pid in PANOS:  # whatever a pano's own heading, a view looks along the compass heading asked for
        for heading, colour in [(40.0, 0), (130.0, 1), (220.0, 2), (320.0, 3)]:
            view = views.view(index[pid], heading).reshape(3, -1).T.astype(float)
            assert np.abs(view - COLOURS[colour]).sum(1).mean() < 30, (pid, heading)


def test_the_mdp_runs_on_streetlearn_data(leveldb):
    city, views = read_streetlearn(leveldb, source="p0", displacement=(0.0, 40.0))
    env = StreetNavEnv(city, 2, views=views, start_radius=0, milestones=5)
    check_env_specs(env)
    nav = StreetNav(city, views, start_radius=0, milestones=5)
    nav.reset(np.random.default_rng(0), heading=0.0)
    out = [nav.step(0) for _ in range(4)]
    # d0 = 40 m, milestones at 32, 24, 16, 8 m: one per pano north, the last with the goal's
    assert [r for r, _, _ in out] == [1.0, 1.0, 1.0, 2.0] and out[-1][1] and nav.city.ids[nav.node] == "p4"
    with pytest.raises(KeyError, match="source pano 'nowhere'"):
        read_streetlearn(leveldb, source="nowhere")
    with pytest.raises(FileNotFoundError, match="not a LevelDB folder"):
        read_streetlearn(leveldb / "missing")


def test_vep_train_runs_on_a_streetlearn_area_in_collector_processes(leveldb, tmp_path):
    from vep_torchrl.cli import main

    run = tmp_path / "run"
    assert main(["train", "env=nav:tiny_area", "encoder=random", f"run_dir={run}", f"env_kwargs.streetlearn={leveldb}",
                 "env_kwargs.displacement=[0.0, 40.0]", "env_kwargs.start_radius=1", "env_kwargs.max_steps=30",
                 "ppo.num_envs=2", "ppo.frames_per_batch=64", "ppo.total_frames=64", "ppo.collector_workers=2",
                 "eval_episodes=1", "encoder_arch.embed_dim=8"]) == 0
    assert (run / "metrics.json").exists()
