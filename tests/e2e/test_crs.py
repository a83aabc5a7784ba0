"""End to end: sizes are ground metres in any projected CRS. The demo region (EPSG:31287,
MGI / Austria Lambert) warped with gdalwarp to web mercator (EPSG:3857, 1.51 map units per
ground metre here) and to UTM 33N (EPSG:32633) and served beside the original must give the
same trees: the same count, the same positions, diameters within 2 % (median), and clouds
that agree within a height cell."""

import io
import json
import math
import subprocess

import laspy
import numpy as np
import pytest
import pyproj

from conftest import start_server
from test_tiles import tile_of, to_merc

LAT = 48.57  # the demo region's latitude
GEOD = pyproj.Geod(ellps="WGS84")
# Every tree, not only the isolated ones: whether two crowns touch can change with the
# resampling of a warp, which would move a tree in or out of the comparison.
ALL = 'trees = "all"\n'



def warp(src, dst, epsg, res, resampling):
    subprocess.run(
        ["gdalwarp", "-q", "-overwrite", "-t_srs", f"EPSG:{epsg}", "-tr", str(res), str(res), "-r", resampling, str(src), str(dst)],
        check=True,
    )


@pytest.fixture(scope="module")
def three_crs(demo_region, tmp_path_factory):
    region, trees = demo_region
    tmp = tmp_path_factory.mktemp("crs")
    # Cells of the same ground size in every CRS: the grid units per ground metre there.
    merc_scale = 1 / math.cos(math.radians(LAT))
    entries = ['[[datasets]]\nname = "native"\n'
               f'orthophoto = "{region / "ortho.tif"}"\ndsm = "{region / "dsm.tif"}"\ndtm = "{region / "dtm.tif"}"\n{ALL}']
    for name, epsg, scale in [("merc", 3857, merc_scale), ("utm", 32633, 0.9997)]:
        for f, res, how in [("ortho", 0.3, "bilinear"), ("dsm", 1.0, "bilinear"), ("dtm", 1.0, "bilinear")]:
            warp(region / f"{f}.tif", tmp / f"{name}-{f}.tif", epsg, res * scale, how)
        entries.append(
            f'[[datasets]]\nname = "{name}"\northophoto = "{tmp / (name + "-ortho.tif")}"\n'
            f'dsm = "{tmp / (name + "-dsm.tif")}"\ndtm = "{tmp / (name + "-dtm.tif")}"\n{ALL}'
        )
    cfg = tmp / "three.toml"
    cfg.write_text("\n".join(entries))
    s = start_server(tmp / "data", args=["--config", str(cfg), "--cache-index", "off"])
    yield s, trees
    assert s.stop() == 0, s.log()


def tiles_of(trees, z=18):
    return sorted({tile_of(*to_merc.transform(t["x"], t["y"]), z) for t in trees})


def inventory(s, name, tiles):
    """Every tree of the tiles: (lon, lat, height, diameter, id, tile)."""
    out = []
    for z, x, y in tiles:
        status, _, body = s.get(f"/datasets/{name}/trees/{z}/{x}/{y}.json")
        assert status == 200, body
        for f in json.loads(body)["features"]:
            p = f["properties"]
            assert f["geometry"]["type"] == "Point"
            lon, lat = f["geometry"]["coordinates"][:2]
            out.append((lon, lat, p["height_m"], p["crown_diameter_m"], p["id"], (z, x, y)))
    return out


def matches(native, other):
    """Pairs (native tree, its counterpart): the nearest apex within 1.5 m, of a height
    within 1 m."""
    pairs = []
    for t in native:
        dist = [GEOD.inv(t[0], t[1], o[0], o[1])[2] for o in other]
        j = int(np.argmin(dist))
        if dist[j] < 1.5 and abs(other[j][2] - t[2]) < 1.0:
            pairs.append((t, other[j], dist[j]))
    return pairs


@pytest.fixture(scope="module")
def inventories(three_crs):
    s, trees = three_crs
    tiles = tiles_of(trees)
    return {name: inventory(s, name, tiles) for name in ["native", "merc", "utm"]}


def test_the_same_trees_in_every_crs(inventories):
    native = inventories["native"]
    assert len(native) >= 60, len(native)
    for name in ["merc", "utm"]:
        other = inventories[name]
        # The warp resamples the heights, so a few small crowns split or merge: counts
        # within 6 %, and nine in ten trees found again at their place and height.
        assert abs(len(other) - len(native)) <= 0.06 * len(native), (name, len(other), len(native))
        pairs = matches(native, other)
        assert len(pairs) >= 0.9 * len(native), (name, len(pairs), len(native))
        offsets = [d for _, _, d in pairs]
        ratios = [o[3] / t[3] for t, o, _ in pairs]
        # Apexes are cell centres, of another grid after the warp: within a cell.
        assert np.median(offsets) < 1.0, (name, np.median(offsets))
        assert abs(np.median(ratios) - 1) < 0.02, (name, np.median(ratios))
        assert np.percentile(np.abs(np.array(ratios) - 1), 80) < 0.1, (name, sorted(ratios))
        print(f"{name}: {len(other)} trees against {len(native)}, {len(pairs)} found again, "
              f"apex offset median {np.median(offsets):.2f} m, diameter ratio median {np.median(ratios):.3f}")


def clouds(s, name, tile):
    """The tile's points in ECEF (crs=4978) by tree id."""
    z, x, y = tile
    status, _, body = s.get(f"/datasets/{name}/trees/{z}/{x}/{y}.las?crs=4978")
    assert status == 200, body
    las = laspy.read(io.BytesIO(body))
    pts = np.vstack([las.x, las.y, las.z]).T
    ids = np.asarray(las["tree_id"])
    return {int(i): pts[ids == i] for i in np.unique(ids)}


def test_clouds_agree_within_a_cell(three_crs, inventories):
    """Each tree found again with the same crown (diameter within 10 %: the warp resamples
    the heights, and a crown cut differently has another cloud by construction, which the
    test above bounds) has a cloud in the same place (centroid within a 1 m cell) and of the
    same size (spread within half a cell), in ECEF metres."""
    s, _ = three_crs
    native = [t for t in inventories["native"] if t[3] >= 6.0][:16]
    for name in ["merc", "utm"]:
        compared = 0
        for t, o, _ in matches(native, inventories[name]):
            if abs(o[3] / t[3] - 1) > 0.1:
                continue
            ref, got = clouds(s, "native", t[5]).get(t[4]), clouds(s, name, o[5]).get(o[4])
            assert ref is not None and got is not None, (name, t)
            assert np.linalg.norm(got.mean(0) - ref.mean(0)) < 1.0, (name, t, got.mean(0) - ref.mean(0))
            assert np.all(np.abs(got.std(0) - ref.std(0)) < 0.5), (name, t, got.std(0), ref.std(0))
            compared += 1
        assert compared >= 10, (name, compared)
