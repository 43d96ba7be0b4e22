#!/usr/bin/env bash
# Mutation testing of the real-time core ([tool.mutmut] in pyproject.toml): every mutant of
# rtloop/core/{loop,envelope,ring,changes,clock}.py against the core's unit tests. CPU-heavy and
# not part of CI: run it by hand, with the python of a venv that has the test extra, as
#   PYTHON=.venv/bin/python bash .ci/mutation.sh ['rtloop.core.clock*' ...]
# (mutant names or fnmatch patterns of them limit the run to those mutants).
# It works in a copy of the tree (mutmut writes mutants/ and its results there), so the work
# tree is left as it was; MUTATION_DIR names the copy (default: a new temporary directory),
# where `mutmut results` and `mutmut show NAME` tell about each surviving mutant afterwards.
set -euo pipefail
cd "$(dirname "$0")/.."
python="${PYTHON:-python3}"
"$python" -m pip show mutmut >/dev/null 2>&1 || "$python" -m pip install --quiet "mutmut>=3.3"
work="${MUTATION_DIR:-$(mktemp -d)}"
mkdir -p "$work"
git ls-files -z --cached --others --exclude-standard | tar --null -T - -cf - | tar -xf - -C "$work"
cd "$work"
echo "mutation: in $work"
nice -n 15 "$python" -m mutmut run --max-children "${MUTATION_CHILDREN:-2}" "$@" || true
"$python" -m mutmut results
