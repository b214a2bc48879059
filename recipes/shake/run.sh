#!/usr/bin/env bash
# Recipe shake: the head shake on the synthetic corpus (paper Sections 4-6).
# Retrieve it from a few examples, evaluate, train the head DBN on the shake, nod
# detections (the nod recipe's when run on the same corpus, else retrieved here),
# synthesize from held-out speech, render previews and relate the head gestures to discourse.
#   ./run.sh                          # the default configuration, every stage
#   ./run.sh --conf conf/tiny.yaml    # the 3-minute smoke test
#   ./run.sh --stage 4 --stop-stage 5 --threshold examples
recipe=shake
gesture=shake
region=head
. "$(dirname "$0")/../common/stages.sh" "$@"
