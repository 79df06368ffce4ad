"""How a run's temporary Prefect server starts: a new workdir's database is a copy of one already
at the migration head (flows._prefect.seed_database), only where Prefect's own default database
would be made; and the server boots early, in the background, as the one the flow then uses
(start_server_early)."""
import sqlite3
from contextlib import closing

import pytest

from flows import _prefect


def _tables_with_rows(db):
    with closing(sqlite3.connect(db)) as con:
        names = [n for (n,) in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        return {n: con.execute(f'SELECT count(*) FROM "{n}"').fetchone()[0] for n in names}, names


@pytest.fixture
def default_database(monkeypatch):
    """No setting that makes seed_database stand aside: Prefect's own default database is in use."""
    for k in ("PREFECT_API_URL", "PREFECT_API_DATABASE_CONNECTION_URL", "PREFECT_SERVER_DATABASE_CONNECTION_URL",
              "REEFMAP_PREFECT_SEED"):
        monkeypatch.delenv(k, raising=False)


def test_a_new_home_gets_a_migrated_empty_database_and_an_existing_one_is_left_alone(tmp_path, default_database):
    home = tmp_path / "home"
    home.mkdir()
    assert _prefect.seed_database(home) is True
    db = home / "prefect.db"
    counts, names = _tables_with_rows(db)
    # Prefect's schema is there (flow runs, task runs, ...), with no row but the migration version
    assert {"flow_run", "task_run", "alembic_version"} <= set(names)
    assert {n: c for n, c in counts.items() if c} == {"alembic_version": 1}
    with closing(sqlite3.connect(db)) as con:
        (head,) = con.execute("SELECT version_num FROM alembic_version").fetchone()
    assert head
    assert not list(home.glob(".prefect.db.*.tmp"))          # the copy's scratch file is gone

    # an existing database (a workdir's earlier runs) is never replaced
    db.write_bytes(b"not a template")
    assert _prefect.seed_database(home) is False
    assert db.read_bytes() == b"not a template"


@pytest.mark.parametrize("env", ["PREFECT_API_URL", "PREFECT_API_DATABASE_CONNECTION_URL", "REEFMAP_PREFECT_SEED"])
def test_no_seed_for_a_persistent_server_another_database_or_when_turned_off(tmp_path, monkeypatch, env):
    monkeypatch.setenv(env, "0" if env == "REEFMAP_PREFECT_SEED" else "http://127.0.0.1:1/api")
    assert _prefect.seed_database(tmp_path) is False
    assert not (tmp_path / "prefect.db").exists()


def test_a_template_that_cannot_be_built_leaves_the_server_to_migrate(tmp_path, monkeypatch, default_database):
    blocker = tmp_path / "cache"
    blocker.write_text("a file where the template folder should be")
    monkeypatch.setenv("REEFMAP_PREFECT_DB_CACHE", str(blocker))
    home = tmp_path / "home"
    home.mkdir()
    assert _prefect.seed_database(home) is False
    assert not (home / "prefect.db").exists()


_EARLY = r"""
import os, sys
from pathlib import Path
from flows import _prefect
_prefect.configure(sys.argv[1])
assert _prefect.start_server_early() is True
assert _prefect.start_server_early() is False          # one per process
_prefect.wait_for_early_server()
from prefect.server.api.server import SubprocessASGIServer
server = SubprocessASGIServer()
assert server.running and server.server_process.poll() is None
from prefect import flow

@flow
def one():
    return 1

assert one() == 1
# the flow's client used that server: still one server process, a child of this one
children = [p for p in Path("/proc").iterdir() if p.name.isdigit() and b"uvicorn" in (p / "cmdline").read_bytes()
            and (p / "stat").read_text().rsplit(")", 1)[1].split()[1] == str(os.getpid())]
print("servers", len(children))
"""


def test_the_early_server_is_the_one_the_flow_uses(tmp_path):
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "REEFMAP_PREFECT_EARLY")}
    r = subprocess.run([sys.executable, "-c", _EARLY, str(tmp_path / "home")], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "servers 1" in r.stdout


@pytest.mark.parametrize("env", ["PREFECT_API_URL", "REEFMAP_PREFECT_EARLY"])
def test_no_early_server_for_a_persistent_one_or_when_turned_off(monkeypatch, env):
    monkeypatch.setattr(_prefect, "_early", None)
    monkeypatch.setenv(env, "0" if env == "REEFMAP_PREFECT_EARLY" else "http://127.0.0.1:1/api")
    assert _prefect.start_server_early() is False
    assert _prefect._early is None
