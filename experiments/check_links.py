"""Every relative link of the repository's Markdown files points at a file or folder that exists.

    python -m experiments.check_links [ROOT]

Reads the tracked `*.md` files (`git ls-files`), takes each `[text](target)` and `![alt](target)` whose target
is not a URL or an in-page anchor, and checks the target (its `#anchor` dropped) relative to the file's folder.
Prints one line per dead link and exits 1 if there is any; `make lint` runs it.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def dead_links(root: str) -> list[str]:
    """'file: target' of every relative link under root that points nowhere."""
    files = subprocess.run(["git", "ls-files", "*.md"], cwd=root, capture_output=True, text=True,
                           check=True).stdout.split()
    dead = []
    for name in files:
        with open(os.path.join(root, name), encoding="utf-8") as f:
            text = re.sub(r"```.*?```", "", f.read(), flags=re.S)  # code blocks hold no links
        for target in LINK.findall(text):
            if re.match(r"^[a-z]+:", target) or target.startswith("#"):
                continue
            path = os.path.normpath(os.path.join(root, os.path.dirname(name), target.split("#", 1)[0]))
            if not os.path.exists(path):
                dead.append(f"{name}: {target}")
    return dead


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    dead = dead_links(args[0] if args else ".")
    for line in dead:
        print(f"dead link: {line}")
    return 1 if dead else 0


if __name__ == "__main__":
    sys.exit(main())
