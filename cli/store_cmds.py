"""Commands for the feature store: extract, info, verify, import-legacy, export."""

from __future__ import annotations

from cli.app import app  # noqa: F401
