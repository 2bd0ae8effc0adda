"""Database engine and sessions (SQLAlchemy 2.x); SQLite under the data folder by default."""

from __future__ import annotations

from pathlib import Path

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
            if background_checkpoint:
                cursor.execute("PRAGMA wal_autocheckpoint=0")
            cursor.close()

        if background_checkpoint:
            _start_checkpointer(engine)
    return engine


def _start_checkpointer(engine: Engine, period_s: float = 1.0) -> None:
    import threading
    import weakref

    ref = weakref.ref(engine)

    def run() -> None:
        while (eng := ref()) is not None:
            try:
                with eng.connect() as connection:
                    connection.exec_driver_sql("PRAGMA wal_checkpoint(PASSIVE)")
            except Exception:  # a busy or closed database: try again next period
                pass
            del eng
            threading.Event().wait(period_s)

    threading.Thread(target=run, name="sqlite-checkpoint", daemon=True).start()


def init_db(url: str, background_checkpoint: bool = False) -> sessionmaker[Session]:
    """Create the tables if needed, add columns newer versions introduced, return a session factory
    (``background_checkpoint``: see :func:`make_engine`; the server uses it)."""
    engine = make_engine(url, background_checkpoint)
    _create_tables(engine)
    _add_missing_columns(engine)
    return sessionmaker(engine, expire_on_commit=False)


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
