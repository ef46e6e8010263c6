#!/usr/bin/env bash
# The test suite on the newest versions that pyproject.toml's bounds allow, without the lock: a throw-away
# venv, then which tests fail, with the installed versions that differ from constraints.txt.
#
#   bash scripts/check_latest.sh [pytest arguments...]     e.g. -m "not slow" for the fast tier
#
# Exit 0 when the suite passes on the newest versions, 1 when a test fails, 2 when the install fails.
set -uo pipefail
cd "$(dirname "$0")/.."
work=$(mktemp -d "${TMPDIR:-/tmp}/sadgs-latest.XXXXXX")
trap 'rm -rf "$work"' EXIT
python3 -m venv "$work/venv"
echo "check_latest: installing the newest versions the bounds allow into $work/venv"
if ! "$work/venv/bin/pip" install -q --upgrade --upgrade-strategy eager -e ".[dev]" >"$work/install.log" 2>&1; then
  tail -20 "$work/install.log"
  echo "check_latest: the install failed (above)"
  exit 2
fi
"$work/venv/bin/pip" freeze --exclude-editable >"$work/installed.txt"
"$work/venv/bin/python" - "$work/installed.txt" constraints.txt <<'EOF'
import re, sys
def pins(path):
    out = {}
    for line in open(path):
        m = re.match(r"^([A-Za-z0-9_.-]+)==([^\s;#]+)", line.strip())
        if m:
            out[re.sub(r"[-_.]+", "-", m[1]).lower()] = m[2]
    return out
installed, locked = pins(sys.argv[1]), pins(sys.argv[2])
newer = [f"{name} {locked.get(name, '(not locked)')} -> {version}" for name, version in sorted(installed.items())
         if locked.get(name) != version]
print(f"check_latest: {len(newer)} of {len(installed)} installed versions differ from constraints.txt"
      + "".join(f"\n  {line}" for line in newer))
EOF
"$work/venv/bin/python" -m pytest -q -p no:cacheprovider --junitxml="$work/junit.xml" "$@" | tee "$work/pytest.log" | tail -5
status=${PIPESTATUS[0]}
"$work/venv/bin/python" - "$work/junit.xml" "$work/installed.txt" <<'EOF'
import re, sys
import xml.etree.ElementTree as ET
failed = [f"{case.get('classname')}::{case.get('name')}" for case in ET.parse(sys.argv[1]).iter("testcase")
          if case.find("failure") is not None or case.find("error") is not None]
versions = {re.sub(r"[-_.]+", "-", line.split("==")[0]).lower(): line.strip() for line in open(sys.argv[2]) if "==" in line}
key = [versions.get(name, f"{name} (not installed)") for name in
       ("torch", "torchvision", "sam2", "gsplat", "open-clip-torch", "transformers", "viser", "ray", "numpy", "pycolmap")]
print(f"check_latest: {len(failed)} tests failed with " + ", ".join(key) + "".join(f"\n  {t}" for t in failed))
EOF
exit "$status"
