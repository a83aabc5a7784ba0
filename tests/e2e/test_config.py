"""Configuration through a TOML file and TREEON_* variables, user rasters, readiness failures
and bad rasters — each with its own server process."""

import shutil
import subprocess

from conftest import start_server


def copy_rasters(demo_region, dest):
    region, _ = demo_region
    dest.mkdir(parents=True)
    for f in ["ortho.tif", "dsm.tif", "dtm.tif"]:
        shutil.copy(region / f, dest / f)
    return dest


def test_config_file_and_env_serve_user_rasters(demo_region, tmp_path):
    rasters = copy_rasters(demo_region, tmp_path / "mine")
    cfg = tmp_path / "treeon.toml"
    cfg.write_text(
        f"""
data_dir = "{tmp_path / 'state'}"
[[datasets]]
name = "weinviertel"
orthophoto = "mine/ortho.tif"
dsm = "mine/dsm.tif"
dtm = "{rasters / 'dtm.tif'}"
min_zoom = 16
max_zoom = 20
trees = "all"
"""
    )
    s = start_server(tmp_path / "unused", env={"TREEON_CONFIG": str(cfg), "TREEON_LISTEN": "127.0.0.1:0"}, pass_data_dir=False)
    try:
        status, body = s.get_json("/datasets")
        assert status == 200
        [ds] = body["datasets"]
        assert ds["name"] == "weinviertel" and ds["min_zoom"] == 16 and ds["max_zoom"] == 20 and ds["trees"] == "all"
        assert (tmp_path / "state").is_dir(), "data_dir from the file was not used"
        assert not any((tmp_path / "state").glob("demo-region*")), "a configured server must not make the demo"
        assert s.get("/trees/21/0/0.las")[0] == 404
        assert s.get_json("/readyz")[0] == 200
        # The raster disappears: not ready, naming the file.
        (rasters / "dsm.tif").unlink()
        status, body = s.get_json("/readyz")
        assert status == 503
        assert body["error"] == "not_ready" and "dsm.tif" in body["message"]
    finally:
        assert s.stop() == 0


def test_readiness_reads_rasters_in_another_crs_and_misses_none_removed(demo_region, tmp_path):
    """A DTM (a VRT) and orthophoto in web mercator beside a DSM in the national grid: each
    readiness probe reads a cell of each through a fresh handle (the DTM's was a whole data
    check per probe), so a removed file is named, and so is a VRT that still opens but whose
    source is gone."""
    rasters = copy_rasters(demo_region, tmp_path / "mine")
    for f in ["ortho", "dtm"]:
        subprocess.run(["gdalwarp", "-q", "-t_srs", "EPSG:3857", str(rasters / f"{f}.tif"), str(rasters / f"{f}-3857.tif")], check=True)
    subprocess.run(["gdalbuildvrt", "-q", str(rasters / "dtm-3857.vrt"), str(rasters / "dtm-3857.tif")], check=True)
    cfg = tmp_path / "treeon.toml"
    cfg.write_text(
        f'[[datasets]]\nname = "mixed"\northophoto = "{rasters / "ortho-3857.tif"}"\n'
        f'dsm = "{rasters / "dsm.tif"}"\ndtm = "{rasters / "dtm-3857.vrt"}"\n'
    )
    s = start_server(tmp_path / "state", args=["--config", str(cfg)])
    try:
        status, body = s.get_json("/readyz")
        assert status == 200, body
        for gone, named in [("dtm-3857.tif", "dtm-3857.vrt"), ("dtm-3857.vrt", "dtm-3857.vrt"),
                            ("ortho-3857.tif", "ortho-3857.tif")]:
            moved = rasters / f"{gone}.away"
            (rasters / gone).rename(moved)
            status, body = s.get_json("/readyz")
            assert status == 503 and named in body["message"], (gone, body)
            moved.rename(rasters / gone)
            assert s.get_json("/readyz")[0] == 200
    finally:
        assert s.stop() == 0


def test_flags_override_env(demo_data, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(demo_data, data)
    s = start_server(data, args=["--listen", "127.0.0.1:0"], env={"TREEON_LISTEN": "127.0.0.1:1"})
    try:
        assert not s.url.endswith(":1"), "the environment won over the flag: " + s.url
        assert s.get_json("/healthz")[0] == 200
    finally:
        assert s.stop() == 0


def test_bad_raster_stops_startup_naming_the_file(tmp_path):
    bad = tmp_path / "dsm.tif"
    bad.write_text("not a raster")
    ortho = tmp_path / "ortho.tif"
    ortho.write_text("")
    cfg = tmp_path / "bad.toml"
    cfg.write_text(
        f"""
[[datasets]]
name = "broken"
orthophoto = "{ortho}"
dsm = "{bad}"
dtm = "{tmp_path / 'missing-dtm.tif'}"
"""
    )
    code, out, err = start_server(tmp_path / "d", args=["--config", str(cfg)], expect_start=False)
    assert code != 0
    assert "ortho.tif" in err and "not a raster" in err, err
    # Fix the orthophoto by pointing at a missing DTM: the message names that file.
    cfg.write_text(cfg.read_text().replace(str(ortho), str(tmp_path / "missing-ortho.tif")))
    code, out, err = start_server(tmp_path / "d", args=["--config", str(cfg)], expect_start=False)
    assert code != 0 and "missing-ortho.tif" in err and "file not found" in err, err


def test_unknown_config_key_is_refused(tmp_path):
    cfg = tmp_path / "typo.toml"
    cfg.write_text('listen = "127.0.0.1:0"\nlisten_addr = "x"\n')
    code, out, err = start_server(tmp_path / "d", args=["--config", str(cfg)], expect_start=False)
    assert code != 0 and "typo.toml" in err and "listen_addr" in err, err


def real_data():
    import os
    from pathlib import Path

    import pytest

    root = os.environ.get("TREEON_REAL_DATA")
    if not root:
        pytest.skip("TREEON_REAL_DATA not set (.ci/run sets it to ../shared/data/real)")
    root = Path(root)
    assert root.is_dir(), f"TREEON_REAL_DATA={root} is not a folder"
    return root


def kootenay_config(tmp_path, extra=""):
    """A config file serving the real Kootenay survey (CHM mode) as dataset `kootenay`."""
    root = real_data() / "kootenay"
    cfg = tmp_path / "k.toml"
    cfg.write_text(
        f"""
[[datasets]]
name = "kootenay"
orthophoto = "{root / 'kootenayOrtho.tif'}"
chm = "{root / 'kootenayCHM.tif'}"
trees = "all"
max_crown_radius_m = 6
{extra}
"""
    )
    return cfg


def test_real_drone_survey_in_chm_mode(tmp_path):
    """Kootenay (British Columbia, EPSG:32611): a real orthophoto with a photogrammetric
    Float64 CHM — CHM-only input, a UTM CRS, nodata in one corner."""
    import io

    import laspy
    import numpy as np
    import pyproj

    cfg = kootenay_config(tmp_path)
    s = start_server(tmp_path / "d", args=["--config", str(cfg)])
    try:
        status, body = s.get_json("/datasets")
        [ds] = body["datasets"]
        assert ds["crs"]["epsg"] == 32611
        w, so, e, n = ds["bounds"]
        merc = pyproj.Transformer.from_crs(4326, 3857, always_xy=True)
        import math

        half = math.pi * 6378137.0
        z = 19
        size = 2 * half / 2**z
        (mw, mn), (me, ms) = merc.transform(w, n), merc.transform(e, so)
        total_trees, total_points = 0, 0
        for x in range(int((mw + half) // size), int((me + half) // size) + 1):
            for y in range(int((half - mn) // size), int((half - ms) // size) + 1):
                status, headers, body = s.get(f"/datasets/kootenay/trees/{z}/{x}/{y}.las")
                assert status == 200, body[:200]
                las = laspy.read(io.BytesIO(body))
                total_trees += int(headers["x-treeon-trees"])
                total_points += len(las.points)
                if len(las.points):
                    assert las.header.parse_crs().to_epsg() == 32611
                    zs = np.asarray(las.z)
                    # CHM mode: z is height above ground; the survey's trees are under 40 m.
                    assert zs.min() >= -0.01 and zs.max() < 40
        # A dense regrowth stand of small conifers: dozens of trees over ~1.6 ha.
        assert total_trees >= 20, total_trees
        assert total_points > 10_000
    finally:
        assert s.stop() == 0
