"""End to end: `treeon seed` (bulk seeding into the cache: skip, kill -9 and resume,
--shard, the PostgreSQL --queue with several workers) and `treeon export` (a static folder
that a plain web server serves). Outputs are checked with laspy, the glTF validator and
sqlite3 / psql, and served back through a real `treeon serve`."""

import io
import json
import os
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import laspy
import pytest

from conftest import BIN, start_server
from test_formats import validate_content

# The demo region at zoom 19 is 121 tiles (at 18: 36), each a fraction of a second with
# the stand-in: long enough to be killed halfway.
ZOOM_KILL = "19"


def run(*args, data_dir, check=True, timeout=600, env=None):
    full = dict(os.environ, TREEON_LOG="warn", **(env or {}))
    p = subprocess.run([str(BIN), *args, "--data-dir", str(data_dir)], capture_output=True,
                       text=True, timeout=timeout, env=full)
    if check:
        assert p.returncode == 0, p.stderr
    return p


def report(p):
    """The JSON totals on stdout's last line."""
    return json.loads(p.stdout.strip().splitlines()[-1])


def plan(data_dir, *args):
    p = run("seed", "--dry-run", *args, data_dir=data_dir)
    last = p.stdout.strip().splitlines()[-1]
    assert last.startswith("total: "), p.stdout
    return int(last.split()[1]), last.split("job ")[1]


def index_rows(data_dir):
    """(z, x, y, format) of every row of the SQLite cache index, with repeats."""
    db = sqlite3.connect(data_dir / "cache" / "index.sqlite")
    try:
        return [tuple(r) for r in db.execute("SELECT z, x, y, format FROM tiles")]
    finally:
        db.close()


def tile_files(data_dir):
    return [p for p in (data_dir / "cache" / "tiles").rglob("*") if p.is_file()]


def check_blob(fmt, body):
    if fmt in ("las", "laz"):
        las = laspy.read(io.BytesIO(body))
        assert las.header.point_count == len(las.points)
    elif fmt == "glb":
        assert body[:4] == b"glTF" and int.from_bytes(body[8:12], "little") == len(body)
    else:
        assert json.loads(body)["type"] == "FeatureCollection"


@pytest.fixture
def data(demo_data, tmp_path):
    import shutil

    d = tmp_path / "data"
    shutil.copytree(demo_data, d)
    shutil.rmtree(d / "cache", ignore_errors=True)
    return d


def test_seed_fills_the_cache_the_server_then_hits(data):
    total, job = plan(data)
    assert total > 0 and job.startswith("seed-demo-")
    r = report(run("seed", "--formats", "glb,laz,json", data_dir=data))
    assert r["tiles"] == total and r["computed"] == total and r["failed"] == 0
    assert r["trees"] > 0
    every = index_rows(data)
    assert len(every) == len(set(every))
    # The three formats of each tile, and the leaves' level-of-detail tiles (internal
    # entries the glbs above the leaves are made of).
    rows = [r for r in every if r[3] != "lod"]
    assert len(rows) == 3 * total
    assert {r[:3] for r in every if r[3] == "lod"} == {r[:3] for r in rows if r[0] == 18}
    # A second run finds everything and computes nothing.
    again = report(run("seed", "--formats", "glb,laz,json", data_dir=data))
    assert (again["computed"], again["skipped"]) == (0, total)
    assert len(index_rows(data)) == len(every)
    # The server answers every seeded tile from the cache, and the bytes read back.
    s = start_server(data)
    try:
        for z, x, y, fmt in sorted(set(rows))[:12]:
            status, h, body = s.get(f"/trees/{z}/{x}/{y}.{fmt}")
            assert status == 200 and h["x-treeon-cache"] == "hit", (z, x, y, fmt)
            check_blob(fmt, body)
    finally:
        assert s.stop() == 0, s.log()


def test_kill_9_then_resume_stores_every_tile_once(data):
    total, _ = plan(data, "--zoom", ZOOM_KILL)
    env = dict(os.environ, TREEON_LOG="warn")
    proc = subprocess.Popen([str(BIN), "seed", "--zoom", ZOOM_KILL, "--formats", "laz,glb",
                             "--data-dir", str(data)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env)
    deadline = time.time() + 300
    index = data / "cache" / "index.sqlite"
    while time.time() < deadline:
        if index.exists() and len(index_rows(data)) >= 20:
            break
        assert proc.poll() is None, "seed ended before it was killed: " + proc.stderr.read().decode()
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = index_rows(data)
    assert 20 <= len(before) < 2 * total, len(before)
    # Every entry the index names is complete (rows are committed after their file).
    r = report(run("seed", "--zoom", ZOOM_KILL, "--formats", "laz,glb", data_dir=data))
    assert r["failed"] == 0 and r["tiles"] == total
    assert r["skipped"] >= len(before) // 2 - 1, (r, len(before))
    assert r["computed"] + r["skipped"] == total
    rows = index_rows(data)
    assert len(rows) == len(set(rows)) == 2 * total, "every tile and format present once"
    # No temporary file is left (the resumed run swept them) and each file is valid.
    files = tile_files(data)
    assert len(files) == 2 * total and not [f for f in files if ".tmp-" in f.name]
    for f in files[:: max(1, len(files) // 20)]:
        check_blob(f.suffix[1:], f.read_bytes())


def test_shards_split_the_area_between_machines(data, tmp_path):
    total, _ = plan(data, "--zoom", "18..19", "--formats", "json")
    seen = []
    for i in range(3):
        n, _ = plan(data, "--zoom", "18..19", "--formats", "json", "--shard", f"{i}/3")
        r = report(run("seed", "--zoom", "18..19", "--formats", "json", "--shard", f"{i}/3", data_dir=data))
        assert r["tiles"] == n and r["computed"] == n
        rows = index_rows(data)
        seen.append(len(rows))
    assert seen[-1] == total, "the shards together are the whole area"
    assert len(set(index_rows(data))) == total, "and no tile was done twice"
    assert 0 < seen[0] < seen[1] < total, "each shard did a part"


def test_seed_usage_errors_are_clear(data, tmp_path):
    p = run("seed", "--zoom", "12", data_dir=data, check=False)
    assert p.returncode != 0 and "serves zoom" in p.stderr
    bad = tmp_path / "area.geojson"
    bad.write_text('{"type":"Point","coordinates":[16.5,48.5]}')
    p = run("seed", "--geojson", str(bad), data_dir=data, check=False)
    assert p.returncode != 0 and str(bad) in p.stderr and "Point" in p.stderr
    p = run("seed", "--cache-index", "off", data_dir=data, check=False)
    assert p.returncode != 0 and "cache" in p.stderr
    p = run("seed", "--shard", "3/3", data_dir=data, check=False)
    assert p.returncode != 0 and "0 ≤ I < N" in p.stderr
    # An area away from the data: nothing to do, and said so.
    r = report(run("seed", "--bbox", "10,40,10.01,40.01", data_dir=data))
    assert r["tiles"] == 0


def test_a_geojson_area_takes_fewer_tiles_than_its_box(data, tmp_path):
    s = start_server(data, args=["--cache-index", "off"])
    try:
        _, ds = s.get_json("/datasets")
    finally:
        s.stop()
    w, so, e, n = ds["datasets"][0]["bounds"]
    tri = tmp_path / "tri.geojson"
    tri.write_text(json.dumps({"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {},
        "geometry": {"type": "Polygon", "coordinates": [[[w, n], [w, so], [e, so], [w, n]]]}}]}))
    box, _ = plan(data, "--zoom", "19", "--bbox", f"{w},{so},{e},{n}")
    part, _ = plan(data, "--zoom", "19", "--geojson", str(tri))
    assert 0.35 * box < part < 0.8 * box, (part, box)


def psql(url, sql):
    return subprocess.run(["psql", url, "-v", "ON_ERROR_STOP=1", "-tAc", sql], capture_output=True,
                          text=True, timeout=60, check=True).stdout.strip()


def test_queue_workers_share_a_job_and_take_over_a_dead_ones_tiles(data, postgres):
    """Three workers on one PostgreSQL queue and one cache (PostgreSQL index, shared
    folder): one is killed with -9 while it holds a claim; the others finish the job, its
    tiles included once the 2 s lease expires; every tile is stored once."""
    psql(postgres, "DROP TABLE IF EXISTS tiles, seed_tiles, _sqlx_migrations")
    store = data / "shared-tiles"
    common = ["seed", "--zoom", ZOOM_KILL, "--formats", "glb", "--queue", postgres, "--lease", "2",
              "--cache-index", postgres, "--cache-store", str(store), "--data-dir", str(data)]
    total, job = plan(data, "--zoom", ZOOM_KILL, "--formats", "glb", "--queue", postgres,
                      "--cache-index", postgres, "--cache-store", str(store))
    env = dict(os.environ, TREEON_LOG="warn")
    start = lambda: subprocess.Popen([str(BIN), *common], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     env=env, text=True)
    victim = start()
    # Kill it once it has done some tiles (it holds the next claim then).
    deadline = time.time() + 300
    while time.time() < deadline:
        try:
            if int(psql(postgres, f"SELECT count(done_at) FROM seed_tiles WHERE job = '{job}'")) >= 5:
                break
        except subprocess.CalledProcessError:
            pass  # the table is not there yet
        assert victim.poll() is None, victim.stderr.read()
        time.sleep(0.05)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    held = int(psql(postgres, f"SELECT count(*) FROM seed_tiles WHERE job = '{job}' AND done_at IS NULL AND claimed_at IS NOT NULL"))
    workers = [start(), start()]
    outs = [w.communicate(timeout=600) for w in workers]
    for w, (out, err) in zip(workers, outs):
        assert w.returncode == 0, err
    reports = [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]
    done_before = int(psql(postgres, f"SELECT count(*) FROM seed_tiles WHERE job = '{job}' AND worker LIKE '%:{victim.pid}'"))
    assert psql(postgres, f"SELECT count(*), count(done_at) FROM seed_tiles WHERE job = '{job}'") == f"{total}|{total}"
    # Both survivors worked; together they did what the victim had not finished.
    assert all(r["tiles"] > 0 for r in reports), reports
    assert sum(r["tiles"] for r in reports) >= total - done_before
    rows = psql(postgres, "SELECT z, x, y, format FROM tiles").splitlines()
    assert len(rows) == len(set(rows)) == total
    assert held <= 1, "a worker holds one claim per job slot (--jobs 1)"


def test_export_writes_a_static_folder(data, tmp_path):
    out = tmp_path / "export"
    r = report(run("export", "--out", str(out), "--formats", "glb,laz,json", data_dir=data))
    assert r["failed"] == 0 and r["tiles"] > 0
    ts = json.loads((out / "tileset.json").read_text())
    uris = []

    def walk(n):
        if "content" in n:
            uris.append(n["content"]["uri"])
        for c in n.get("children", []):
            walk(c)

    walk(ts["root"])
    assert uris and all((out / u).is_file() for u in uris), "every content URI resolves"
    glbs = sorted(out.rglob("*.glb"))
    assert len(glbs) == len(uris)
    validate_content(glbs[:8])
    for f in sorted(out.rglob("*.laz"))[:5]:
        check_blob("laz", f.read_bytes())
    # The same bytes as the server's, and the same tileset for the whole dataset.
    s = start_server(data, args=["--cache-index", "off"])
    try:
        _, _, served = s.get("/tileset.json?tiling=explicit")  # what an export writes
        assert json.loads(served) == ts
        z, x, y = uris[0].removeprefix("trees/").removesuffix(".glb").split("/")
        _, _, body = s.get(f"/trees/{z}/{x}/{y}.glb")
        assert body == (out / f"trees/{z}/{x}/{y}.glb").read_bytes()
    finally:
        s.stop()
    # A rerun completes the folder and writes nothing new; a foreign folder is refused.
    again = report(run("export", "--out", str(out), "--formats", "glb,laz,json", data_dir=data))
    assert again["computed"] == 0 and again["skipped"] == again["tiles"]
    foreign = tmp_path / "site"
    foreign.mkdir()
    (foreign / "index.html").write_text("hello")
    p = run("export", "--out", str(foreign), data_dir=data, check=False)
    assert p.returncode != 0 and "not empty" in p.stderr
