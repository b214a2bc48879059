#!/usr/bin/env bash
# Recipe regress: the regress gesture (hands circling toward the body) on the synthetic corpus (paper Sections 4-6).
# Retrieve it from a few examples, evaluate, train the hands DBN on the so_what, to_fro, regress
# detections (the so_what, to_fro recipe's when run on the same corpus, else retrieved here),
# synthesize from held-out speech, render previews and relate the hands gestures to discourse.
#   ./run.sh                          # the default configuration, every stage
#   ./run.sh --conf conf/tiny.yaml    # the 3-minute smoke test
#   ./run.sh --stage 4 --stop-stage 5 --threshold examples
recipe=regress
gesture=regress
region=hands
. "$(dirname "$0")/../common/stages.sh" "$@"
