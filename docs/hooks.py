"""MkDocs hook (mkdocs.yml ``hooks``): puts the committed OpenAPI description,
``openapi/openapi.json``, into the site as ``openapi.json`` for the API reference page."""

from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File, Files

SPEC = Path(__file__).resolve().parent.parent / "openapi" / "openapi.json"


def on_files(files: Files, config) -> Files:
    files.append(File.generated(config, "openapi.json", abs_src_path=str(SPEC)))
    return files
