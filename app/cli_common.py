"""What every data command shares: the data-folder options and opening the catalog."""

from __future__ import annotations

import argparse
import sys

from tactilab.app.settings import Settings


def open_data(args: argparse.Namespace):
    """``(settings, sessions)`` of the data folder the options name; interrupted recordings are recovered first."""
    from tactilab.backend.demos.catalog import recover_interrupted
    from tactilab.backend.storage.db import init_db

    settings = Settings.from_env(data_dir=args.data_dir, database_url=args.database_url)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    sessions = init_db(settings.resolved_database_url)
    recovered = recover_interrupted(sessions, settings.data_dir)
    if recovered:
        print(
            f"recovered {len(recovered)} interrupted recording(s): demo {', '.join(map(str, recovered))} marked incomplete",
            file=sys.stderr,
        )
    return settings, sessions


def add_data_arguments(parser: argparse.ArgumentParser) -> None:
    """``--data-dir``, ``--database-url`` and ``--json`` on ``parser``."""
    parser.add_argument("--data-dir", default=None, help="data folder (default ./data or $TACTILAB_DATA_DIR)")
    parser.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite in the data folder)")
    parser.add_argument("--json", action="store_true", help="only the JSON line on stdout")


_DRAW_OPTIONS = (
    # flag, type, metavar, default, help before the default, the default's own words
    ("--chunk-samples", int, "K", 1, "every inference draws K chunks and follows their mean (1–64", "1: one draw"),
    (
        "--noise-scale",
        float,
        "S",
        1.0,
        "scale of the sampler's noise, 0 to 4 (0: the deterministic chunk from the noise prior's centre, at one draw's cost",
        "1",
    ),
    (
        "--draw-threads",
        int,
        "N",
        1,
        "sample the K draws in N groups at once, each on its own thread (1–8; fp32: the same chunks, faster where "
        "cores are free; int8: each group quantises its own activations",
        "1: one batched run",
    ),
)


def add_draw_arguments(parser: argparse.ArgumentParser, default_note: str | None = None) -> None:
    """``--chunk-samples K``, ``--noise-scale S``, ``--draw-threads N``: how every trial's inference draws its chunk.

    ``default_note`` None: defaults 1, 1.0 and 1; otherwise all default to None (keep what the caller
    already has, e.g. a study plan's rollout options) and the note is added to each help text."""
    keep = default_note is not None
    for flag, kind, metavar, default, text, default_words in _DRAW_OPTIONS:
        parser.add_argument(
            flag,
            type=kind,
            default=None if keep else default,
            metavar=metavar,
            help=f"{text}; default {default_note if keep else default_words})",
        )


def add_precision_argument(parser: argparse.ArgumentParser, default_note: str | None = None) -> None:
    """``--precision {fp32,int8}``: which of an export's models every trial runs (``RolloutConfig.precision``).

    ``default_note`` None: default "fp32"; otherwise None (keep the caller's) with the note in the help."""
    parser.add_argument(
        "--precision",
        choices=("fp32", "int8"),
        default=None if default_note is not None else "fp32",
        help="which exported models run: fp32, or int8 (the dynamically quantised condition and denoiser of "
        "`tactilab export --int8`; the encoders stay fp32); default " + (default_note or "fp32"),
    )
