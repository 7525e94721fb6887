#!/usr/bin/env bash
# What motion-rvq needs beyond a machine's own PyTorch environment, for a machine without network
# access (a cluster's compute node, an offline GPU box), gathered here, where pip reaches its
# index, into one folder to copy there:
#   DIR/wheels/   this project's wheel, and hydra-core, omegaconf and antlr4-python3-runtime at the
#                 versions this environment runs (all pure Python: any platform, any Python >= 3.10),
#                 and the wheels of any PACKAGE==VERSION named after DIR
#   DIR/motions/  the 20 DeepMimic clips of pybullet_data (1.4 MB), so that data=demo builds there
#                 without pybullet: +data.builder_kwargs.motions_dir=DIR/motions
#   DIR/install.sh  installs the wheels with no network, without their dependencies (torch,
#                 lightning, tensorboard, numpy, matplotlib and rich are the machine's), and lists
#                 what the project requires that the machine still lacks
# Usage (from anywhere, with the project's environment active):
#   benchmarks/offline_bundle.sh DIR [PACKAGE==VERSION ...]
# There:
#   bash DIR/install.sh            # into the active environment
#   bash DIR/install.sh /tmp/site  # into a folder, then the PYTHONPATH and PATH lines it prints
set -euo pipefail
if [ $# -lt 1 ]; then
  echo "usage: benchmarks/offline_bundle.sh DIR [PACKAGE==VERSION ...]" >&2
  exit 2
fi
out=$1
shift
root=$(cd "$(dirname "$0")/.." && pwd)
PY=${PYTHON:-python}
mkdir -p "$out/wheels"
out=$(cd "$out" && pwd)
pins=$("$PY" - <<'EOF'
from importlib.metadata import PackageNotFoundError, version
names = ["hydra-core", "omegaconf", "antlr4-python3-runtime"]
try:
    print(" ".join(f"{n}=={version(n)}" for n in names))
except PackageNotFoundError as e:
    raise SystemExit(f"offline_bundle: {e.name} is not installed here: install the project first (pip install -e .)")
EOF
)
# shellcheck disable=SC2086
"$PY" -m pip wheel -q --no-deps -w "$out/wheels" "$root" $pins "$@"
motions=$("$PY" - <<'EOF'
import os
try:
    import pybullet_data
except ImportError:
    raise SystemExit("offline_bundle: pybullet is not installed here, and data=demo's clips come from it: "
                     "install the project first (pip install -e .)")
print(os.path.join(pybullet_data.getDataPath(), "data", "motions"))
EOF
)
rm -rf "$out/motions"
cp -r "$motions" "$out/motions"
cat >"$out/install.sh" <<'EOF'
#!/usr/bin/env bash
# Installs these wheels with no network and no dependencies: into the active environment, or into
# the folder given (then add the two variables it prints). Lists the project's requirements that
# are still missing; data=demo without pybullet: +data.builder_kwargs.motions_dir=<this folder>/motions
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
PY=${PYTHON:-python3}
if [ $# -ge 1 ]; then
  mkdir -p "$1"
  target=$(cd "$1" && pwd)
  "$PY" -m pip install -q --no-index --no-deps --no-compile --upgrade --target "$target" "$here"/wheels/*.whl
  export PYTHONPATH="$target${PYTHONPATH:+:$PYTHONPATH}"
  echo "export PYTHONPATH=\"$target\${PYTHONPATH:+:\$PYTHONPATH}\" PATH=\"$target/bin:\$PATH\""
else
  "$PY" -m pip install -q --no-index --no-deps "$here"/wheels/*.whl
fi
"$PY" - "$here" <<'PYEOF'
import re
import sys
from importlib.metadata import PackageNotFoundError, requires, version

missing = []
for req in requires("motion-rvq") or []:
    if "extra ==" in req:
        continue
    name = re.split(r"[<>=!~ ;\[]", req, maxsplit=1)[0]
    try:
        version(name)
    except PackageNotFoundError:
        missing.append(req)
print("motion-rvq installed; still missing here:", ", ".join(missing) or "nothing")
if any(req.startswith("pybullet") for req in missing):
    print(f"  data=demo without pybullet: +data.builder_kwargs.motions_dir={sys.argv[1]}/motions")
PYEOF
EOF
chmod +x "$out/install.sh"
clips=$(find "$out/motions" -name '*.txt' | wc -l)
echo "offline_bundle: $(ls "$out/wheels" | wc -l) wheels and $clips clip files in $out ($(du -sh "$out" | cut -f1));" \
  "there: bash $(basename "$out")/install.sh [FOLDER]"
