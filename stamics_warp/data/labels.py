"""The instance/class table stored beside a sequence as ``labels.json``.

Format (version 1)::

    {"version": 1,
     "classes":   {"1": "floor", "2": "wall", ...},          # class id -> class name
     "instances": {"1": {"class": "floor", "class_id": 1}, ...}}  # instance id -> class

Instance id 0 and class id 0 mean background / no object; per-pixel instance ids are stored
as uint16 PNGs (``results/instance%06d.png``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

LABELS_VERSION = 1


@dataclass
class SceneLabels:
    """Instance id -> class, and class id -> name.

    Attributes:
        instance_classes: instance id -> class name.
        instance_class_ids: instance id -> class id.
        class_names: class id -> class name.
    """

    instance_classes: dict[int, str] = field(default_factory=dict)
    instance_class_ids: dict[int, int] = field(default_factory=dict)
    class_names: dict[int, str] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "version": LABELS_VERSION,
            "classes": {str(k): v for k, v in sorted(self.class_names.items())},
            "instances": {
                str(k): {"class": self.instance_classes[k], "class_id": int(self.instance_class_ids[k])}
                for k in sorted(self.instance_classes)
            },
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))

    @staticmethod
    def load(path: str | Path) -> "SceneLabels":
        """Read ``labels.json``; ValueError naming the file and key on malformed content."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"labels file not found: {path}")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path} line {exc.lineno}: invalid JSON ({exc.msg})") from None
        if not isinstance(data, dict) or "instances" not in data or "classes" not in data:
            raise ValueError(f"{path}: labels JSON must be an object with 'classes' and 'instances'")
        labels = SceneLabels()
        try:
            labels.class_names = {int(k): str(v) for k, v in data["classes"].items()}
            for key, entry in data["instances"].items():
                labels.instance_classes[int(key)] = str(entry["class"])
                labels.instance_class_ids[int(key)] = int(entry["class_id"])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"{path}: malformed labels entry ({type(exc).__name__}: {exc})") from None
        return labels
