"""Write the OpenAPI 3.1 document of the API: ``python -m service.openapi [PATH]`` (``make openapi``).

The committed ``openapi/openapi.json`` must equal this output (tests/service/test_openapi.py).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from jobs.settings import Settings
from service.app import create_app

DEFAULT_PATH = Path(__file__).resolve().parents[1] / "openapi" / "openapi.json"


def spec_text() -> str:
    spec = create_app(Settings(redis_url=None)).openapi()
    return json.dumps(spec, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    path = Path(argv[0]) if argv else DEFAULT_PATH
    path.write_text(spec_text(), encoding="utf-8")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
