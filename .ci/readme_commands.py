"""Print the set-up commands of README.md's "Set-up: two commands" section, one per
line, exactly as a user copies them (the fenced bash blocks of that section), so that
CI runs what the README says and nothing else."""

import re
import sys
from pathlib import Path

text = Path(sys.argv[1] if len(sys.argv) > 1 else "README.md").read_text(encoding="utf-8")
section = re.search(r"^## Set-up: two commands\n(.*?)(?=^## )", text, re.S | re.M)
if section is None:
    sys.exit("README.md has no '## Set-up: two commands' section")
blocks = re.findall(r"```bash\n(.*?)\n```", section.group(1), re.S)
if len(blocks) != 2 or any("\n" in b.strip() for b in blocks):
    sys.exit(f"README.md's set-up section should hold two one-line bash blocks; found {blocks!r}")
print("\n".join(b.strip() for b in blocks))
