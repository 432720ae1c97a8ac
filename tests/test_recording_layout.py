"""The shipped Foxglove layout (issue 13, item 5): up to date with its generator, and every topic and cycle
field it names exists in a recording."""
from __future__ import annotations

import json
import re

import numpy as np

from rtctrl.record import CYCLE_DTYPE
from rtctrl.recording.foxglove_channels import NATIVE_CHANNELS
from rtctrl.recording.layout import ERROR_TOPIC, LAYOUT_FILE, layout_text
from rtctrl.recording.schemas import CHANNELS, CYCLE_TOPIC, LOG_TOPIC, SCENE_TOPIC


def _panels(node):
    if isinstance(node, dict):
        if node.get("type") == "panel":
            yield node
        for v in node.values():
            yield from _panels(v)
    elif isinstance(node, list):
        for v in node:
            yield from _panels(v)


def test_layout_file_is_generated():
    assert LAYOUT_FILE.read_text() == layout_text(), "run python -m rtctrl.recording.layout --write"


def test_layout_names_only_recorded_topics_and_fields():
    doc = json.loads(LAYOUT_FILE.read_text())
    panels = {p["panelType"]: p for p in _panels(doc["content"])}
    assert set(panels) == {"ThreeDee", "Plot", "Log"}
    by_type: dict[str, list] = {}
    for p in _panels(doc["content"]):
        by_type.setdefault(p["panelType"], []).append(p)
    assert list(by_type["ThreeDee"][0]["config"]["topics"]) == [SCENE_TOPIC]
    assert by_type["Log"][0]["config"]["topicToRender"] == LOG_TOPIC
    known = set(CHANNELS) | set(NATIVE_CHANNELS) | {ERROR_TOPIC}
    values = [s["value"] for p in by_type["Plot"] for s in p["config"]["paths"]]
    assert len(by_type["Plot"]) == 3 and len(values) == 3 + 4 + 3
    for value in values:
        topic, path = re.fullmatch(r"(/[\w/]+)\.(.+)", value).groups()
        assert topic in known, value
        if topic == CYCLE_TOPIC:                       # a field of the cycle record, index within its shape
            name, index = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", path).groups()
            field = CYCLE_DTYPE.fields[name][0]
            assert (index is None) == (field.shape == ()), value
            assert index is None or int(index) < int(np.prod(field.shape)), value
    script = doc["userScripts"]["rtctrl-tracking-error"]["sourceCode"]
    assert f'"{CYCLE_TOPIC}"' in script and f'"{ERROR_TOPIC}"' in script and ERROR_TOPIC.startswith("/studio_script/")
