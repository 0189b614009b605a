"""Paths of the shipped configuration files the rigs load."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: The Elmo Harmonica profile of the Care-O-bot 3 (config/, not packaged).
ELMO_CONFIG = REPO / "config" / "care-o-bot-3-elmo.toml"
