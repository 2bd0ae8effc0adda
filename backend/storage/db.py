"""Database engine and sessions (SQLAlchemy 2.x); SQLite under the data folder by default."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import create_engine, event, inspect, text
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from .models import Base


def default_database_url(data_dir: Path) -> str:
    """``sqlite:///<data_dir>/tactilab.db``."""
    return f"sqlite:///{(Path(data_dir) / 'tactilab.db').resolve()}"


def make_engine(url: str) -> Engine:
    """Engine for ``url``; for SQLite: WAL journal and foreign keys on, usable from threads."""
    is_sqlite = url.startswith("sqlite")
    engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30} if is_sqlite else {})
    if is_sqlite:

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection, _record):  # pragma: no cover - trivial
            cursor = dbapi_connection.cursor()
            # WAL: readers (the dashboard) never block the recorder's writes.
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.close()

    return engine


def init_db(url: str) -> sessionmaker[Session]:
    """Create the tables if needed, add columns newer versions introduced, return a session factory."""
    engine = make_engine(url)
    Base.metadata.create_all(engine)
    _add_missing_columns(engine)
    return sessionmaker(engine, expire_on_commit=False)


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
