"""The shipped Foxglove layout: every topic and field it plots is in a real service MCAP or a
real playback MCAP, and each of its panels is placed in the layout."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from estimator_svc.apps.playback import play_one
from estimator_svc.runtime import config as cfg_mod

from .conftest import record_service

LAYOUT = Path(__file__).resolve().parents[1] / "foxglove" / "friction-estimator.layout.json"
PATH = re.compile(
    r"^(?P<topic>/[\w/]+)(?P<filter>\{(?P<key>\w+)==\"(?P<value>\w+)\"\})?\.(?P<field>\w+)$"
)
"""A message path as the layout writes them: /topic.field, or /topic{key=="value"}.field."""


def _messages(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Every message by topic; a channel without a message (the service's /log, when it
    logged nothing) maps to an empty list."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        out: dict[str, list[dict[str, Any]]] = {c.topic: [] for c in summary.channels.values()}
        for _, channel, message in reader.iter_messages():
            out[channel.topic].append(json.loads(message.data))
    return out


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[dict[str, Any]]]:
    """The messages of a service MCAP (a second of the paper drive on a virtual bus, in real
    time) and of its playback's results.mcap, by topic."""
    tmp = tmp_path_factory.mktemp("foxglove")
    cfg, service_mcap = record_service({"directory": str(tmp / "log")}, 1.0)
    assert isinstance(cfg, cfg_mod.ServiceConfig) and isinstance(service_mcap, Path)
    play_one(service_mcap, cfg, tmp / "pb")
    return {**_messages(service_mcap), **_messages(tmp / "pb" / "results.mcap")}


def _layout() -> dict[str, Any]:
    layout: dict[str, Any] = json.loads(LAYOUT.read_text())
    return layout


def _placed(node: object) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert isinstance(node, dict), node
    assert node["direction"] in ("row", "column") and 0 < node["splitPercentage"] < 100
    return _placed(node["first"]) + _placed(node["second"])


def test_every_panel_of_the_layout_is_placed_once() -> None:
    layout = _layout()
    assert sorted(_placed(layout["layout"])) == sorted(layout["configById"])


def test_every_plotted_path_is_in_a_real_mcap(recordings: dict[str, list[dict[str, Any]]]) -> None:
    layout = _layout()
    paths = [
        p["value"]
        for pid, panel in layout["configById"].items()
        if pid.startswith("Plot!")
        for p in panel["paths"]
    ]
    assert len(paths) >= 20
    for value in paths:
        m = PATH.match(value)
        assert m is not None, value
        msgs = recordings.get(m["topic"])
        assert msgs, f"{value}: no {m['topic']} in the service or playback MCAP"
        if m["key"]:
            # A corner filter: the key exists (one corner here: the front left one).
            assert all(m["key"] in msg for msg in msgs), value
            msgs = [msg for msg in msgs if msg[m["key"]] == m["value"]] or msgs
        assert any(isinstance(msg.get(m["field"]), (int, float)) for msg in msgs), (
            f"{value}: no numeric {m['field']} in {m['topic']}"
        )
    log_panels = [p for pid, p in layout["configById"].items() if pid.startswith("Log!")]
    assert all(p["topicToRender"] in recordings for p in log_panels)
