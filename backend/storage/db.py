"""Database engine and sessions (SQLAlchemy 2.x); SQLite under the data folder by default."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from sqlalchemy import create_engine, event, inspect, text
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from tactilab.backend.storage.models import Base


def default_database_url(data_dir: Path) -> str:
    """``sqlite:///<data_dir>/tactilab.db``."""
    return f"sqlite:///{(Path(data_dir) / 'tactilab.db').resolve()}"


def make_engine(url: str, background_checkpoint: bool = False) -> Engine:
    """Engine for ``url``; for SQLite: WAL journal and foreign keys on, usable from threads.

    ``background_checkpoint``: copy the WAL into the database from a background thread
    (once a second) instead of inside whichever commit crosses the threshold — that commit
    would stall for the checkpoint's fsync (a long-running server's latency tail).
    """
    is_sqlite = url.startswith("sqlite")
    engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30} if is_sqlite else {})
    if is_sqlite:

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection, _record):  # pragma: no cover - trivial
            cursor = dbapi_connection.cursor()
            # WAL: readers (the dashboard) never block the recorder's writes.
            cursor.execute("PRAGMA journal_mode=WAL")
            # WAL + NORMAL: a commit survives the process dying (the case the recorder and the
            # trial runner guard against) without an fsync per commit, which under a campaign
            # was the API's latency tail; only a power cut can lose the last commits.
            cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            # A WAL that was checkpointed to its end is cut back to this size when writing restarts.
            cursor.execute(f"PRAGMA journal_size_limit={WAL_LIMIT_BYTES}")
            if background_checkpoint:
                cursor.execute("PRAGMA wal_autocheckpoint=0")
            cursor.close()

        if background_checkpoint:
            _start_checkpointer(engine)
    return engine


WAL_LIMIT_BYTES = 16 * 2**20
"""Above this size the background checkpointer truncates the WAL (it grows while readers never pause)."""
TRUNCATE_WAIT_MS = 200
"""How long a periodic truncating checkpoint may hold writers back before it gives up until the next period."""


def wal_path(engine: Engine) -> Path | None:
    """The WAL file of a SQLite file database, else None."""
    database = engine.url.database if engine.url.get_backend_name() == "sqlite" else None
    return Path(database + "-wal") if database and database != ":memory:" else None


def checkpoint_and_truncate(sessions_or_engine, wait_ms: int = 30_000) -> bool:
    """Copy the WAL into the database and cut it to zero bytes (clean shutdown; the checkpointer
    when the WAL is large). Returns True when the WAL was fully checkpointed."""
    engine = sessions_or_engine if isinstance(sessions_or_engine, Engine) else sessions_or_engine.kw["bind"]
    if engine.url.get_backend_name() != "sqlite":
        return True
    with engine.connect() as connection:
        connection.exec_driver_sql(f"PRAGMA busy_timeout={int(wait_ms)}")
        try:
            busy, _log, _done = connection.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)").one()
        finally:
            connection.exec_driver_sql("PRAGMA busy_timeout=30000")
    return busy == 0


def _start_checkpointer(engine: Engine, period_s: float = 1.0) -> None:
    import threading
    import weakref

    ref = weakref.ref(engine)
    wal = wal_path(engine)

    def checkpoint(eng: Engine) -> None:
        if wal is not None and wal.exists() and wal.stat().st_size > WAL_LIMIT_BYTES:
            checkpoint_and_truncate(eng, TRUNCATE_WAIT_MS)
            return
        with eng.connect() as connection:
            connection.exec_driver_sql("PRAGMA wal_checkpoint(PASSIVE)")

    def run() -> None:
        while (eng := ref()) is not None:
            try:
                checkpoint(eng)
            except Exception:  # a busy or closed database: try again next period
                pass
            del eng
            threading.Event().wait(period_s)

    threading.Thread(target=run, name="sqlite-checkpoint", daemon=True).start()


def init_db(url: str, background_checkpoint: bool = False) -> sessionmaker[Session]:
    """Create the tables if needed, add columns newer versions introduced, return a session factory
    (``background_checkpoint``: see :func:`make_engine`; the server uses it)."""
    engine = make_engine(url, background_checkpoint)
    with _schema_lock(engine):
        _create_tables(engine)
        _add_missing_columns(engine)
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def _schema_lock(engine: Engine) -> Iterator[None]:
    """Hold an exclusive lock on ``<database>.schema-lock`` while the schema is created or upgraded.

    Processes opening one fresh SQLite file at once (a collection's workers, the server, a CLI)
    otherwise race: the first connection's switch to WAL and the read-then-write of
    ``create_all`` make SQLite answer "database is locked" at once, without waiting out its busy
    timeout. Other databases (and in-memory SQLite) need no lock.
    """
    database = engine.url.database if engine.url.get_backend_name() == "sqlite" else None
    if not database or database == ":memory:":
        yield
        return
    import fcntl

    try:
        lock_file = open(database + ".schema-lock", "a")
    except OSError:  # no folder, or a read-only one: SQLite's own error is the one to show
        yield
        return
    with lock_file:
        fcntl.flock(lock_file, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock_file, fcntl.LOCK_UN)


def _create_tables(engine: Engine, attempts: int = 5) -> None:
    """``create_all``, tolerating another process creating the same tables at the same moment
    (its check-then-create is not atomic across processes: a collection's workers, the
    server and a CLI all open the database at start-up)."""
    from sqlalchemy.exc import OperationalError

    for attempt in range(attempts):
        try:
            Base.metadata.create_all(engine)
            return
        except OperationalError as exc:
            if "already exists" not in str(exc) or attempt == attempts - 1:
                raise


def _add_missing_columns(engine: Engine) -> None:
    """Additive schema upgrades: a nullable column in the models but not in an older database is added."""
    inspector = inspect(engine)
    with engine.begin() as connection:
        for table in Base.metadata.sorted_tables:
            present = {column["name"] for column in inspector.get_columns(table.name)}
            for column in table.columns:
                if column.name not in present and column.nullable:
                    kind = column.type.compile(dialect=engine.dialect)
                    connection.execute(text(f'ALTER TABLE "{table.name}" ADD COLUMN "{column.name}" {kind}'))
