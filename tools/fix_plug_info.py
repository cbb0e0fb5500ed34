"""Fill in the CMake placeholders usdGenSchema leaves in schemas/resources/plugInfo.json.

A codeless schema plugin has no library: LibraryPath is empty and the resources are beside
plugInfo.json (docs/design.md, "USD facts posable relies on"). Rewrites the file only when its content changes.
"""

from __future__ import annotations

import sys
from pathlib import Path

PLACEHOLDERS = {
    '"@PLUG_INFO_LIBRARY_PATH@"': '""',
    '"@PLUG_INFO_RESOURCE_PATH@"': '"."',
    '"@PLUG_INFO_ROOT@"': '"."',
}


def main(path: str = "schemas/resources/plugInfo.json") -> int:
    file = Path(path)
    text = file.read_text()
    fixed = text
    for placeholder, value in PLACEHOLDERS.items():
        fixed = fixed.replace(placeholder, value)
    if fixed != text:
        file.write_text(fixed)
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
