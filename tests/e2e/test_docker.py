"""The docker/ files, checked without a Docker engine by running what they run:

- the runtime stage of docker/Dockerfile installs, with their dependencies, every Debian
  package that provides a shared library the `treeon` binary loads (the image is
  debian:bookworm-slim, this machine's Debian 12);
- docker/compose.yaml: the `seed` service's command and then the `treeon` service's, with
  the file's environment (only the service host names pointed at loopback: PostgreSQL from
  the `postgres` fixture for `db`, an S3 server for `minio`), seed the demo region into the
  shared cache and serve it from there.
"""

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from conftest import BIN, ROOT, start_server

DOCKERFILE = ROOT / "docker" / "Dockerfile"
COMPOSE = ROOT / "docker" / "compose.yaml"


def runtime_stage():
    """The lines of the Dockerfile's last stage (the image that ships)."""
    text = DOCKERFILE.read_text().replace("\\\n", " ")
    stages = re.split(r"^FROM ", text, flags=re.M)
    return "FROM " + stages[-1]


def apt_packages(stage):
    m = re.search(r"apt-get install (.*?)(&&|$)", stage, flags=re.M)
    assert m, "no apt-get install in the runtime stage"
    return [w for w in m.group(1).split() if not w.startswith("-")]


def package_of(path):
    real = os.path.realpath(path)
    for candidate in (real, real.removeprefix("/usr"), "/usr" + real):
        p = subprocess.run(["dpkg", "-S", candidate], capture_output=True, text=True)
        if p.returncode == 0:
            return p.stdout.split(":")[0].strip()
    return None


def test_runtime_image_has_every_library_the_binary_loads():
    stage = runtime_stage()
    assert stage.startswith("FROM debian:bookworm-slim"), "the checks below assume Debian 12"
    listed = apt_packages(stage)
    deps = subprocess.run(
        ["apt-cache", "depends", "--recurse", "--no-recommends", "--no-suggests", "--no-conflicts",
         "--no-breaks", "--no-replaces", "--no-enhances", *listed],
        capture_output=True, text=True, check=True, timeout=300).stdout
    installed = set(listed)
    for line in deps.splitlines():
        line = line.strip()
        if line.startswith(("Depends:", "PreDepends:")):
            installed.add(line.split(":", 1)[1].strip().strip("<>"))
        elif line and not line.startswith(("|", "<")) and ":" not in line:
            installed.add(line)
    # bookworm-slim holds the Essential and required packages.
    base = subprocess.run(["dpkg-query", "-W", "-f", "${Package} ${Essential} ${Priority}\n"],
                          capture_output=True, text=True, check=True).stdout
    installed |= {l.split()[0] for l in base.splitlines() if " yes " in l or l.endswith(" required")}
    ldd = subprocess.run(["ldd", str(BIN)], capture_output=True, text=True, check=True).stdout
    libs = [l.split("=>")[1].split()[0] for l in ldd.splitlines() if "=>" in l and "/" in l.split("=>")[1]]
    assert len(libs) > 20, ldd
    missing = {}
    for lib in libs:
        pkg = package_of(lib)
        assert pkg, f"{lib} belongs to no Debian package: the image could not provide it"
        name = pkg.split(":")[0]
        if name not in installed:
            missing[lib] = name
    assert not missing, f"the runtime stage lacks {sorted(set(missing.values()))} for {missing}"
    # What the rest of the stage copies exists in the build (the weights ship with the image).
    assert (ROOT / "model" / "weights").is_dir()
    # The image serves the shipped network: TREEON_MODEL names a weights folder it copies.
    m = re.search(r"TREEON_MODEL=/opt/treeon/weights/(\S+)", stage)
    assert m, "the runtime stage sets no TREEON_MODEL"
    shipped = ROOT / "model" / "weights" / m.group(1)
    assert (shipped / "config.json").is_file() and (shipped / "model.safetensors").is_file(), shipped
    assert re.search(r'^ENTRYPOINT \["treeon"\]', stage, flags=re.M)
    assert re.search(r'^CMD \["serve"\]', stage, flags=re.M)


def expand(value, env):
    """Compose's `${VAR:-default}` and `$${…}` (a literal `$`), from `env` only."""
    value = re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: env.get(m.group(1)) or m.group(2), str(value))
    value = re.sub(r"\$\{(\w+)\}", lambda m: env.get(m.group(1), ""), value)
    return value.replace("$$", "$")


def service(doc, name):
    s = doc["services"][name]
    env = {k: expand(v, {}) for k, v in s.get("environment", {}).items()}
    cmd = [expand(c, {}) for c in s.get("command", [])]
    return env, cmd


def to_loopback(env, cmd, pg_url, s3_env, data_dir):
    """The service's environment and command with `db` and `minio` on loopback."""
    out = dict(os.environ, TREEON_LOG="warn")
    for k, v in env.items():
        if v.startswith("postgres://"):
            assert "@db:5432/" in v, v
            v = pg_url
        elif k == "AWS_ENDPOINT":
            assert v == "http://minio:9000", v
            v = s3_env["AWS_ENDPOINT"]
        out[k] = v
    out["TREEON_DATA_DIR"] = str(data_dir)
    cmd = [pg_url if c.startswith("postgres://") else c for c in cmd]
    return out, cmd


def test_compose_services_seed_and_serve_through_the_shared_cache(postgres, s3, demo_data, tmp_path):
    doc = yaml.safe_load(COMPOSE.read_text())
    assert {"treeon", "seed", "db", "minio", "minio-init"} <= set(doc["services"])
    assert doc["services"]["db"]["image"].startswith("postgis/postgis:")
    # The bucket the init job makes is the one the cache store names.
    server_env, server_cmd = service(doc, "treeon")
    assert "treeon-cache" in " ".join(doc["services"]["minio-init"]["entrypoint"])
    assert server_env["TREEON_CACHE_STORE"].startswith("s3://treeon-cache/")
    seed_env, seed_cmd = service(doc, "seed")
    assert seed_cmd[0] == "seed" and "--queue" in seed_cmd
    assert server_cmd == ["serve"]
    subprocess.run(["psql", postgres, "-v", "ON_ERROR_STOP=1", "-tAc",
                    "DROP TABLE IF EXISTS tiles, seed_tiles, _sqlx_migrations"], check=True,
                   capture_output=True, timeout=60)
    d = tmp_path / "var-lib-treeon"
    shutil.copytree(demo_data, d)
    shutil.rmtree(d / "cache", ignore_errors=True)
    # The seed service, as compose runs it (ENTRYPOINT treeon + its command); the zooms of
    # the file are the whole demo region at 17..19 (166 tiles, seconds with the stand-in).
    env, cmd = to_loopback(seed_env, seed_cmd, postgres, s3, d)
    p = subprocess.run([str(BIN), *cmd], env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["failed"] == 0 and r["computed"] > 0
    # The server service, with the listen address moved to a free loopback port.
    env, cmd = to_loopback(server_env, server_cmd, postgres, s3, d)
    env["TREEON_LISTEN"] = "127.0.0.1:0"
    s = start_server(d, args=cmd[1:], env=env, pass_data_dir=False)
    try:
        assert s.get("/readyz")[0] == 200
        rows = subprocess.run(["psql", postgres, "-tAc", "SELECT z, x, y FROM tiles WHERE format = 'glb' AND z = 18 LIMIT 3"],
                              capture_output=True, text=True, check=True).stdout.split()
        assert rows
        for row in rows:
            z, x, y = row.split("|")
            status, h, body = s.get(f"/trees/{z}/{x}/{y}.glb")
            assert status == 200 and h["x-treeon-cache"] == "hit" and body[:4] == b"glTF"
    finally:
        assert s.stop() == 0, s.log()
