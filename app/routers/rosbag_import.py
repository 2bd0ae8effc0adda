"""ROS bag import from the Demos page: bags and topic map named by their paths on the server's machine."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from fastapi import APIRouter
from pydantic import BaseModel, Field, StringConstraints

from tactilab.app.limits import NamePath
from tactilab.app.security import operator_only
from tactilab.app.services import ServicesDep
from tactilab.backend.demos.rosbag_import import MAX_BAGS, BagError, import_rosbags
from tactilab.backend.demos.rosbag_topics import TopicMapError, load_topic_map
from tactilab.backend.errors import Invalid

router = APIRouter(prefix="/api/datasets", tags=["datasets"])

ServerPath = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=4096)]


class RosbagImportIn(BaseModel):
    """Paths on the server: the bags (a ROS 1 ``.bag`` file or a ROS 2 bag folder each) and the topic map TOML."""

    bags: list[ServerPath] = Field(min_length=1, max_length=MAX_BAGS)
    topics: ServerPath


class RosbagImportOut(BaseModel):
    """The demos the bags became, in the order of ``bags``."""

    dataset: str
    imported: list[int]


def _unprocessable(field: str, message: str) -> Invalid:
    return Invalid(message, field=field)


@router.post("/{name}/import-rosbag", status_code=201, response_model=RosbagImportOut, **operator_only(400, 404, 409, 413))
def import_rosbag(name: NamePath, body: RosbagImportIn, services: ServicesDep) -> RosbagImportOut:
    """Import each bag as a demo of dataset ``name``; every bag is checked first (422 naming the field, nothing written)."""
    try:
        topic_map = load_topic_map(Path(body.topics))
    except TopicMapError as exc:
        raise _unprocessable("topics", str(exc)) from None
    try:
        demos = import_rosbags([Path(b) for b in body.bags], topic_map, services.sessions, services.settings.data_dir, name)
    except TopicMapError as exc:  # a bag without a label: the map is what lacks it
        raise _unprocessable("topics", str(exc)) from None
    except BagError as exc:
        field = "dataset" if str(exc).startswith("dataset:") else "bags"
        raise _unprocessable(field, str(exc)) from None
    return RosbagImportOut(dataset=name, imported=[d.id for d in demos])
