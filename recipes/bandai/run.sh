#!/usr/bin/env bash
# Hand gestures of the Bandai-Namco Research Motion Dataset (real optical mocap, no speech):
# waves (dataset-2) and bye / byebye / guide (dataset-1) retrieved from a few example takes in
# streams joined from clips with distractors (walk, bow, respond, call, ...). Stages 0-5 and 8;
# without speech, stages 6, 7 and 9 are skipped. Needs ../shared/data (or $TORCHGESTURE_DATA).
#   ./run.sh                          # the default configuration
#   ./run.sh --conf conf/tiny.yaml    # the smoke test
recipe=bandai
gesture="wave_both wave_left wave_right bye byebye guide"
region=hands
recipe_help="Bandai-Namco waves, bye, byebye and guide (hands), stages 0-5, 8 and 11"
. "$(dirname "$0")/../common/stages.sh" "$@"
