"""Komatsuna reader (RGB-coded leaf labels, name fields, pairs) and the procedural plant generator."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from monai_igg.data import (
    DataLoadError,
    LongitudinalDataset,
    decode_label_png,
    encode_label_png,
    komatsuna_name,
    komatsuna_pairs,
    parse_komatsuna_name,
    series_palette,
    simulate_plant_growth,
)
from monai_igg.data.__main__ import main as cli

# colours that differ in a single channel by one step, plus white and pure primaries
COLOURS = [
    (255, 0, 0),
    (0, 255, 0),
    (0, 0, 255),
    (10, 20, 30),
    (10, 20, 31),
    (10, 21, 30),
    (11, 20, 30),
    (255, 255, 255),
    (1, 0, 0),
    (0, 0, 1),
]


def _random_labels(rng, shape, n):
    lab = rng.integers(0, n + 1, size=shape)
    lab[0, 0] = 0
    lab.flat[1 : n + 1] = np.arange(1, n + 1)  # every label present
    return lab


def test_decoder_recovers_every_rgb_code(tmp_path):
    rng = np.random.default_rng(0)
    labels = _random_labels(rng, (40, 50), len(COLOURS))
    rgb = np.zeros((40, 50, 3), dtype=np.uint8)
    for k, c in enumerate(COLOURS, start=1):
        rgb[labels == k] = c
    path = tmp_path / "label_00_01_002_03.png"
    Image.fromarray(rgb).save(path)
    decoded, colours = decode_label_png(path)
    assert decoded.shape == (40, 50) and decoded.dtype == np.int64
    assert set(colours.values()) == set(COLOURS)  # every RGB code found, black excluded
    assert (decoded == 0).sum() == (labels == 0).sum()
    for k, c in enumerate(COLOURS, start=1):  # one id per colour, exactly its pixels
        ids = np.unique(decoded[labels == k])
        assert len(ids) == 1 and colours[int(ids[0])] == c
    # an explicit palette fixes the ids; an RGBA image decodes the same
    palette = {c: 100 + k for k, c in enumerate(COLOURS)}
    Image.fromarray(np.concatenate([rgb, np.full((40, 50, 1), 255, np.uint8)], -1)).save(tmp_path / "rgba.png")
    dec2, _ = decode_label_png(tmp_path / "rgba.png", palette)
    for k, c in enumerate(COLOURS, start=1):
        assert np.all(dec2[labels == k] == palette[c])
    with pytest.raises(DataLoadError, match="not in the palette"):
        decode_label_png(path, {COLOURS[0]: 1})


def test_encode_decode_roundtrip_and_errors(tmp_path):
    labels = np.zeros((8, 8), dtype=np.int64)
    labels[2:4, 2:6] = 1
    labels[5:7, 1:3] = 2
    encode_label_png(labels, {1: (9, 9, 9), 2: (9, 9, 10)}, tmp_path / "a.png")
    dec, col = decode_label_png(tmp_path / "a.png")
    assert np.array_equal(dec, labels) and col == {1: (9, 9, 9), 2: (9, 9, 10)}
    with pytest.raises(ValueError, match="non-black"):
        encode_label_png(labels, {1: (0, 0, 0), 2: (1, 1, 1)}, tmp_path / "b.png")
    with pytest.raises(FileNotFoundError):
        decode_label_png(tmp_path / "missing.png")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(DataLoadError, match="broken.png"):
        decode_label_png(tmp_path / "broken.png")


def test_name_fields_and_hours():
    info = parse_komatsuna_name("x/multi_label/label_02_04_009_05.png")
    assert info == {"view": 2, "plant": 4, "day": 9, "step": 5, "hours": 24 * 9 + 4 * 5, "series": "02_04"}
    assert parse_komatsuna_name("label_00_00_001_01.png", hours_per_step=2.0)["hours"] == 26.0
    assert parse_komatsuna_name("label_00_00_001_01.png", time_fn=lambda a, b, c, d: 10 * c + d)["hours"] == 11.0
    assert komatsuna_name(1, 2, 3, 4) == "label_01_02_003_04.png"
    with pytest.raises(ValueError, match="pattern"):
        parse_komatsuna_name("rgb_00_00_000_00.png")


def _write_series(root, view, plant, frames):
    for day, step in frames:
        lab = np.zeros((16, 16), dtype=np.int64)
        lab[4:8, 4 : 6 + day] = 1
        encode_label_png(lab, {1: (0, 200, 0)}, root / "multi_label" / komatsuna_name(view, plant, day, step))


def test_pairs_per_series(tmp_path):
    _write_series(tmp_path, 0, 0, [(0, 0), (0, 3), (1, 0)])  # 0 h, 12 h, 24 h
    _write_series(tmp_path, 1, 0, [(0, 1), (2, 2)])  # same plant, other camera: a separate series
    (tmp_path / "multi_label" / "notes.txt").write_text("ignored")
    first = komatsuna_pairs(tmp_path)
    assert [(e["subject"], e["source_hours"], e["target_hours"], e["interval_hours"]) for e in first] == [
        ("00_00", 0.0, 12.0, 12.0),
        ("00_00", 0.0, 24.0, 24.0),
        ("01_00", 4.0, 56.0, 52.0),
    ]
    assert Path(first[0]["source"]).name == "label_00_00_000_00.png"
    assert len(komatsuna_pairs(tmp_path, "consecutive")) == 3
    assert len(komatsuna_pairs(tmp_path, "all")) == 4
    assert len(komatsuna_pairs(tmp_path / "multi_label", "all", max_interval_hours=20)) == 2
    out = tmp_path / "k.json"
    assert cli(["komatsuna-datalist", "--root", str(tmp_path), "--out", str(out)]) == 0
    assert json.loads(out.read_text())["numTraining"] == 3


@pytest.fixture(scope="module")
def plants(tmp_path_factory):
    root = tmp_path_factory.mktemp("plants")
    gt = simulate_plant_growth(root, num_plants=2, size=64, num_days=2, steps_per_day=3, hours_per_step=8.0, seed=5)
    return root, gt


def test_plants_keep_every_leaf_from_the_first_frame_and_grow(plants):
    root, gt = plants
    assert len(gt["plants"]) == 2
    for p in gt["plants"]:
        files = [root / f["file"] for f in p["frames"]]
        assert [parse_komatsuna_name(f, hours_per_step=8.0)["hours"] for f in files] == [0, 8, 16, 24, 32, 40]
        assert [f["hours"] for f in p["frames"]] == [0, 8, 16, 24, 32, 40]
        first, colours = decode_label_png(files[0])
        assert len(colours) == p["num_leaves"]  # all leaves visible in frame 0 (the young ones tiny)
        areas = np.array([f["leaf_area"] for f in p["frames"]])
        assert np.all(np.diff(areas, axis=0) >= 0)  # leaves never shrink
        assert (areas[-1] > areas[0]).sum() >= p["num_leaves"] // 2  # the not-yet-initiated ones wait
        assert min(p["frames"][0]["visible_area"]) >= 2
        assert max(p["frames"][0]["visible_area"]) > 10 * min(p["frames"][0]["visible_area"])  # tiny young leaves
        plant_area = [f["plant_area"] for f in p["frames"]]
        assert plant_area == sorted(plant_area) and plant_area[-1] > plant_area[0]
        # the reported visible areas are the label-map pixel counts, in leaf order (by colour)
        pal = {tuple(c): int(k) for k, c in p["colours"].items()}
        lab, _ = decode_label_png(files[-1], pal)
        assert [int((lab == k + 1).sum()) for k in range(p["num_leaves"])] == p["frames"][-1]["visible_area"]
        sp = series_palette(files)
        assert set(sp) == set(pal) and sorted(sp.values()) == list(range(1, p["num_leaves"] + 1))


def test_plants_are_deterministic_and_cached(plants, tmp_path):
    root, gt = plants
    again = simulate_plant_growth(
        tmp_path, num_plants=2, size=64, num_days=2, steps_per_day=3, hours_per_step=8.0, seed=5
    )
    for p, q in zip(gt["plants"], again["plants"]):
        for f, g in zip(p["frames"], q["frames"]):
            assert (
                hashlib.sha256((root / f["file"]).read_bytes()).digest()
                == hashlib.sha256((tmp_path / g["file"]).read_bytes()).digest()
            )
    stamp = (tmp_path / gt["plants"][0]["frames"][0]["file"]).stat().st_mtime_ns
    simulate_plant_growth(tmp_path, num_plants=2, size=64, num_days=2, steps_per_day=3, hours_per_step=8.0, seed=5)
    assert (tmp_path / gt["plants"][0]["frames"][0]["file"]).stat().st_mtime_ns == stamp  # reused, not rewritten


def test_plant_datalist_feeds_the_dataset(plants):
    root, gt = plants
    ds = LongitudinalDataset(root / "datalist.json", cache_rate=0.0)
    assert ds.task == "plant" and ds.covariate_names == ["interval_hours"]
    assert len(ds) == 2 * 5
    item = ds[1]
    assert item["source"].shape == (3, 64, 64) and item["source_label"].shape == (1, 64, 64)
    assert float(item["covariates"][0]) == pytest.approx(item["interval_hours"] / 48.0)  # PLANT_COVARIATES
    assert "16 hours" in item["text"]
    # leaf ids agree between the two frames of a pair (one palette per pair)
    s, t = item["source_label"][0].numpy(), item["target_label"][0].numpy()
    assert set(np.unique(s)) == set(np.unique(t))
    assert ((s > 0) & (t > 0) & (s != t)).sum() < ((s > 0) & (t > 0)).sum() * 0.5
