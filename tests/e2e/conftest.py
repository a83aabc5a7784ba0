"""Fixtures for the end-to-end tests: a real `treeon serve` process on a loopback port.

The binary is target/debug/treeon unless TREEON_BIN names another. Each server gets its
own data dir; the demo region is generated once per session and shared by copying the
data dir, which keeps the suite fast.
"""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("TREEON_BIN", ROOT / "target" / "debug" / "treeon"))
ARTIFACTS = ROOT / "tests" / "artifacts"


class Server:
    def __init__(self, proc, url, data_dir, log_path):
        self.proc = proc
        self.url = url
        self.data_dir = data_dir
        self.log_path = log_path

    def get(self, path, headers=None):
        """GET path: (status, headers, body bytes) — 4xx/5xx do not raise."""
        req = urllib.request.Request(self.url + path, headers=headers or {})
        try:
            with urllib.request.urlopen(req, timeout=120) as r:
                return r.status, dict(r.headers), r.read()
        except urllib.error.HTTPError as e:
            return e.code, dict(e.headers), e.read()

    def get_json(self, path):
        status, headers, body = self.get(path)
        return status, json.loads(body)

    def log(self):
        return Path(self.log_path).read_text(errors="replace")

    def stop(self, timeout=20):
        """SIGTERM, then wait: returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError("server did not stop within %ss of SIGTERM" % timeout)
        return self.proc.returncode


def paint_lidar_orthophoto(laz, out):
    """An orthophoto painted from a LiDAR survey's colours at 0.5 m
    (trainer/scripts/lidar_orthophoto.py), for the surveys that have none (pycrown)."""
    p = subprocess.run(
        [sys.executable, str(ROOT / "trainer" / "scripts" / "lidar_orthophoto.py"),
         str(laz), str(out), "--cell", "0.5"],
        capture_output=True, text=True, timeout=300,
    )
    assert p.returncode == 0, p.stderr
    return out


def start_server(data_dir, args=(), env=None, expect_start=True, timeout=180, pass_data_dir=True):
    """Starts `treeon serve` on an ephemeral port and waits for its URL line."""
    assert BIN.exists(), f"{BIN} missing: build it first (make test does)"
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    log_path = data_dir.parent / (data_dir.name + ".stderr.log")
    full_env = dict(os.environ)
    full_env.setdefault("TREEON_LOG", "info")
    full_env.update(env or {})
    cmd = [str(BIN), "serve", *args]
    if "TREEON_LISTEN" not in full_env and "--listen" not in args:
        cmd += ["--listen", "127.0.0.1:0"]
    if pass_data_dir and "TREEON_DATA_DIR" not in full_env and "--data-dir" not in args:
        cmd += ["--data-dir", str(data_dir)]
    stderr = open(log_path, "w")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, env=full_env, text=True)
    if not expect_start:
        out, _ = proc.communicate(timeout=timeout)
        stderr.close()
        return proc.returncode, out, Path(log_path).read_text()
    deadline = time.time() + timeout
    url = None
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        m = re.search(r"listening on (http://[^/\s]+)", line)
        if m:
            url = m.group(1)
            break
    if url is None:
        proc.kill()
        raise AssertionError("server did not start:\n" + Path(log_path).read_text())
    return Server(proc, url, data_dir, log_path)


@pytest.fixture(scope="session")
def demo_data(tmp_path_factory):
    """A data dir holding the generated demo region (made by a first server start)."""
    d = tmp_path_factory.mktemp("demo-data") / "data"
    s = start_server(d)
    assert s.stop() == 0
    return d


@pytest.fixture(scope="session")
def server(demo_data, tmp_path_factory):
    """A running server on the demo region, shared by the read-only tests."""
    d = tmp_path_factory.mktemp("shared") / "data"
    shutil.copytree(demo_data, d)
    s = start_server(d)
    yield s
    code = s.stop()
    assert code == 0, "server did not exit cleanly on SIGTERM:\n" + s.log()


@pytest.fixture(scope="session")
def demo_region(demo_data):
    """The demo region folder and its ground truth."""
    dirs = [p for p in demo_data.iterdir() if p.is_dir() and p.name.startswith("demo-region")]
    assert len(dirs) == 1, dirs
    region = dirs[0]
    trees = json.loads((region / "trees.json").read_text())
    return region, trees


def _pg_bin(name):
    found = sorted(Path("/usr/lib/postgresql").glob(f"*/bin/{name}"))
    if found:
        return str(found[-1])
    path = shutil.which(name)
    assert path, f"{name} not found: install PostgreSQL (make deps-test does)"
    return path


@pytest.fixture(scope="session")
def postgres(tmp_path_factory):
    """A throwaway PostgreSQL on a free loopback port (trust auth, no other listener):
    yields the URL of an empty database `treeon`. initdb refuses to run as root, so as root
    the cluster belongs to the `postgres` user that Debian's package creates."""
    import socket
    import tempfile

    as_root = os.geteuid() == 0
    # Not under pytest's tmp dir: the postgres user must be able to reach it.
    base = Path(tempfile.mkdtemp(prefix="treeon-pg-"))
    data = base / "data"
    run_as = ["runuser", "-u", "postgres", "--"] if as_root else []
    if as_root:
        shutil.chown(base, "postgres")
        os.chmod(base, 0o755)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    subprocess.run(run_as + [_pg_bin("initdb"), "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8"],
                   check=True, capture_output=True, timeout=120)
    opts = f"-c listen_addresses=127.0.0.1 -c port={port} -c unix_socket_directories={base} -c fsync=off"
    subprocess.run(run_as + [_pg_bin("pg_ctl"), "-D", str(data), "-o", opts, "-l", str(base / "log"), "-w", "start"],
                   check=True, capture_output=True, timeout=120)
    try:
        subprocess.run([_pg_bin("createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "treeon"],
                       check=True, capture_output=True, timeout=60)
        yield f"postgresql://postgres@127.0.0.1:{port}/treeon"
    finally:
        subprocess.run(run_as + [_pg_bin("pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop"],
                       capture_output=True, timeout=120)
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture(scope="session")
def s3(tmp_path_factory):
    """An S3-compatible server on a free loopback port (moto's standalone server, from
    PyPI: MinIO is on neither apt nor PyPI) with an empty bucket `treeon-cache`; yields
    the environment that points object_store's S3 client at it."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    log = open(tmp_path_factory.mktemp("s3") / "moto.log", "w")
    exe = Path(sys.executable).with_name("moto_server")
    proc = subprocess.Popen([str(exe), "-H", "127.0.0.1", "-p", str(port)], stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 60
        while True:
            try:
                req = urllib.request.Request(url + "/treeon-cache", method="PUT")
                urllib.request.urlopen(req, timeout=5).read()
                break
            except (urllib.error.URLError, ConnectionError):
                assert time.time() < deadline and proc.poll() is None, "moto_server did not start"
                time.sleep(0.3)
        yield {
            "AWS_ACCESS_KEY_ID": "treeon-test",
            "AWS_SECRET_ACCESS_KEY": "treeon-test-secret",
            "AWS_REGION": "us-east-1",
            "AWS_ENDPOINT": url,
            "AWS_ALLOW_HTTP": "true",
        }
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        log.close()


@pytest.fixture(scope="session")
def artifacts():
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS
