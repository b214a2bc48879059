# The stage driver of every recipe (sourced by recipes/<name>/run.sh; not executable).
#
# run.sh sets   recipe (its directory name), gesture (one label, or several separated by spaces)
#               and region (head|hands), then sources this file with its arguments.
# Stages:       0 prepare   1 reduce   2 prefilter   3 tune   4 retrieve   5 evaluate
#               6 train_dbn   7 synthesize   8 render   9 analyze   10 train_generator
#               11 learned_retrieval
# A stage that finishes writes exp/.done/N (the digest of the configuration it read, the files it
# wrote, its duration) and its output to exp/log/stage_N.log; a later run skips it while the
# digest matches. --stage N reruns N..stop-stage
# whatever their markers say; rerunning a stage removes the markers of the stages after it.
# docs/recipes.md describes the stages, the outputs and the configuration.

set -euo pipefail

: "${recipe:?run.sh must set recipe}" "${gesture:?run.sh must set gesture}" "${region:?run.sh must set region}"
recipe_dir=$(cd "$(dirname "${BASH_SOURCE[1]}")" && pwd)
common=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo=$(cd "$common/../.." && pwd)

stage_names=(prepare reduce prefilter tune retrieve evaluate train_dbn synthesize render analyze train_generator
             learned_retrieval)
# the stages each stage reads the outputs of (checked when it runs without them)
stage_deps=("" "0" "0" "0" "3" "4" "4" "6" "4 7" "6" "3 6 7" "0")

help_message="usage: $0 [options] [--KEY VALUE ...]

Recipe '$recipe': ${recipe_help:-gesture $gesture ($region)}.
Stages: $(for k in "${!stage_names[@]}"; do printf '%s %s  ' "$k" "${stage_names[k]}"; done)

options:
  --stage N        first stage to run; N..stop-stage run even when done (default: 0, done stages skipped)
  --stop-stage M   last stage to run (default 11)
  --conf FILE      configuration over conf/default.yaml (default conf/default.yaml); e.g. conf/tiny.yaml
  --exp DIR        experiment directory (default $recipe_dir/exp/<conf name>)
  --data DIR       where corpora are built (default $recipe_dir/data)
  --KEY VALUE      override one configuration key, e.g. --dbn-states 8 (dashes = underscores)
  -h, --help       this message"

stage=0
stop_stage=11
conf=$recipe_dir/conf/default.yaml
exp=
data=
. "$common/parse_options.sh"

if [ -z "${PYTHON:-}" ]; then
  if [ -x "$repo/.venv/bin/python" ]; then PYTHON=$repo/.venv/bin/python; else PYTHON=python3; fi
fi
export PYTHONPATH="$repo${PYTHONPATH:+:$PYTHONPATH}"

tg() { "$PYTHON" -m torchgesture.cli "$@"; }
steps() { "$PYTHON" "$common/steps.py" "$@"; }
# several steps / torchgesture commands, separated by ---, in one Python process (one import)
batch() { "$PYTHON" "$common/steps.py" batch "$@"; }
# the "threshold" of a threshold JSON written by steps.py tune (one key per line)
json_threshold() { sed -n 's/^  "threshold": \(.*\),$/\1/p' "$1"; }
# Does the torchgesture CLI have this subcommand (and, optionally, this option)? Read from the
# sources: starting Python for it would cost seconds per call.
has_cli() {
  local module=$repo/torchgesture/cli/${1//-/_}.py
  grep -q "\"${1//-/_}\"" "$repo/torchgesture/cli/__main__.py" && [ -f "$module" ] || return 1
  [ $# -lt 2 ] || grep -q -- "\"$2\"" "$module"
}
need_cli() {
  has_cli "$1" || { echo "$0: stage $k needs 'torchgesture $1', which this checkout does not have yet" >&2; exit 3; }
}

# ---------------------------------------------------------------------------- configuration
[ -f "$conf" ] || { [ -f "$recipe_dir/$conf" ] && conf=$recipe_dir/$conf; } || _die_usage "no config file $conf"
conf=$(cd "$(dirname "$conf")" && pwd)/$(basename "$conf")
tag=$(basename "$conf" .yaml)
exp=$(mkdir -p "${exp:-$recipe_dir/exp/$tag}" && cd "${exp:-$recipe_dir/exp/$tag}" && pwd)
data=$(mkdir -p "${data:-$recipe_dir/data}" && cd "${data:-$recipe_dir/data}" && pwd)
_config_args=("$recipe_dir/conf/default.yaml" "$conf" --base "gesture=$gesture" --base "region=$region")
for _o in "${config_overrides[@]+"${config_overrides[@]}"}"; do _config_args+=(--set "$_o"); done
_shell=$("$PYTHON" "$common/config.py" "${_config_args[@]}" --write-yaml "$exp/config.yaml") || exit 1
eval "$_shell"
read -ra gestures <<< "$gesture"

if [ -f "$recipe_dir/local/prepare.py" ]; then
  corpus=$data/$recipe-${stage_hash[0]:0:8}
else
  corpus=$data/synthetic-${corpus_minutes}min-seed${corpus_seed}-${stage_hash[0]:0:8}
fi
retrieval_opts=(--region "$region" --examples "$corpus/examples.csv" --codes "$reduce_codes"
                --max-gap "$reduce_max_gap" --start-step "$segment_start_step" --scales "$segment_scales"
                --nu "$prefilter_nu" --target-accuracy "$prefilter_target_accuracy" --sigma "$retrieval_sigma"
                --contrast "$retrieval_contrast" --warp-weight "$retrieval_warp_weight" --detrend "${reduce_detrend:-none}"
                --velocity "$retrieval_velocity" --features "${retrieval_features:-angles}"
                --dim-weights "${retrieval_dim_weights:-none}" --cohort "${retrieval_cohort:-0}")

# ---------------------------------------------------------------------------- helpers
# record (and print) what the running stage wrote
wrote() {
  local f
  for f in "$@"; do
    echo "  wrote $f"
    echo "$f" >> "$exp/.done/$k.tmp"
  done
}

no_speech() {
  if [ "${corpus_speech}" != true ]; then
    echo "  skipped: the $recipe corpus has no speech (corpus_speech: false)"
    return 0
  fi
  return 1
}

# The exp dir of a sibling recipe (named after the gesture): this exp path with the component
# naming this recipe replaced (recipes/nod/exp/default -> recipes/shake/exp/default).
sibling_exp() {
  local parts i
  IFS=/ read -ra parts <<< "$exp"
  for ((i = ${#parts[@]} - 1; i >= 0; i--)); do
    if [ "${parts[i]}" = "$recipe" ]; then parts[i]=$1; (IFS=/; echo "${parts[*]}"); return; fi
  done
}

# the session whose speech drives the synthesis: $1, or for "auto" the last search session with
# speech (else the last session with speech)
synthesis_session() {
  if [ "$1" != auto ]; then
    [ -f "$corpus/$1.wav" ] || { echo "$0: no $corpus/$1.wav (dbn_holdout)" >&2; return 1; }
    echo "$1"
    return
  fi
  local name pick=""
  for name in $(awk -F, 'NR > 1 && $2 == "search" { print $1 }' "$corpus/splits.csv" | sort); do
    [ -f "$corpus/$name.wav" ] && pick=$name
  done
  [ -n "$pick" ] || pick=$(basename "$(ls "$corpus"/*.wav | tail -n 1)" .wav)
  echo "$pick"
}

# `torchgesture retrieve` has options for sigma, the warp weight, contrast, detrending, velocity, the features
# and dimension weights; the other retrieval settings are its fixed defaults (the paper's), which stages 1-3 must then use as well
check_retrieve_settings() {
  local bad=() key want
  for key in reduce_codes=32 reduce_max_gap=5 segment_start_step=5 segment_scales=30 prefilter_nu=0.05 \
             prefilter_target_accuracy=0.85; do
    want=${key#*=}; key=${key%%=*}
    [ "${!key}" = "$want" ] || bad+=("$key is ${!key}, the CLI's $want")
  done
  if [ ${#bad[@]} -gt 0 ]; then
    printf '%s: torchgesture retrieve has no option for these settings, so stage 4 would not match stages 1-3:\n' "$0" >&2
    printf '  %s\n' "${bad[@]}" >&2
    exit 1
  fi
}

# the `torchgesture retrieve` command for gesture $1 into $2 at the threshold in $3 (threshold
# JSON), in the array retrieve_cmd
retrieve_command() {
  retrieve_cmd=(torchgesture retrieve "$corpus" --examples "$corpus/examples.csv" --gesture "$1" --region "$region"
                --threshold "$(json_threshold "$3")" --sigma "$retrieval_sigma" --warp-weight "$retrieval_warp_weight"
                --quiet --out "$2")
  if [ "$retrieval_contrast" = true ]; then retrieve_cmd+=(--contrast); else retrieve_cmd+=(--no-contrast); fi
  if [ "${reduce_detrend:-none}" != none ]; then retrieve_cmd+=(--detrend "$reduce_detrend"); fi
  if [ "$retrieval_velocity" = true ]; then retrieve_cmd+=(--velocity); fi
  retrieve_cmd+=(--features "${retrieval_features:-angles}" --dim-weights "${retrieval_dim_weights:-none}"
                --cohort "${retrieval_cohort:-0}")
}

# ---------------------------------------------------------------------------- stages
stage_0() {  # prepare: build the corpus (shared by every exp that asks for the same corpus_* keys)
  # one builder at a time (two recipes started together wait for each other, then share it)
  exec {lock}> "$corpus.lock"
  flock "$lock"
  if [ -f "$corpus/.complete" ]; then
    echo "  $corpus is complete already"
  else
    local tmp=$corpus.tmp.$$
    rm -rf "$tmp" "$corpus"
    if [ -f "$recipe_dir/local/prepare.py" ]; then
      "$PYTHON" "$recipe_dir/local/prepare.py" "$tmp" --config "$exp/config.yaml"
    else
      tg make-corpus "$tmp" --minutes "$corpus_minutes" --seed "$corpus_seed" \
        --session-minutes "$corpus_session_minutes" --examples-per-gesture "$corpus_examples_per_gesture" --quiet
    fi
    touch "$tmp/.complete"
    mv -T "$tmp" "$corpus"
  fi
  exec {lock}>&-
  steps corpus-id "$corpus" > "$exp/corpus.id"
  echo "$corpus" > "$exp/corpus.path"
  wrote "$corpus" "$exp/corpus.id"
}

stage_1() {  # reduce: the kept-frame fraction of the LBG-VQ temporal reduction
  steps reduce "$corpus" "${retrieval_opts[@]}" --gesture "${gestures[0]}" --out "$exp/kept_fraction.txt"
  wrote "$exp/kept_fraction.txt"
}

stage_2() {  # prefilter: one-class SVMs on the examples' per-dimension stds
  steps prefilter "$corpus" "${retrieval_opts[@]}" --gesture "${gestures[@]}" \
    --out "$exp/prefilter_{gesture}.json"
  for g in "${gestures[@]}"; do wrote "$exp/prefilter_$g.json"; done
}

stage_3() {  # tune: the decision threshold by 3-fold CV on the tune sessions
  steps tune "$corpus" "${retrieval_opts[@]}" --gesture "${gestures[@]}" \
    --truth "$corpus/truth.csv" --policy "$threshold" --folds "$threshold_folds" --out "$exp/threshold_{gesture}.json"
  for g in "${gestures[@]}"; do wrote "$exp/threshold_$g.json"; done
}

stage_4() {  # retrieve: every session, at the tuned threshold
  need_cli retrieve
  local g files=() cmds=()
  for g in "${gestures[@]}"; do
    retrieve_command "$g" "$exp/detections_$g.csv" "$exp/threshold_$g.json"
    cmds+=("${retrieve_cmd[@]}" ---)
    files+=("$exp/detections_$g.csv")
  done
  batch "${cmds[@]}"
  wrote "${files[@]}"
  { head -n 1 "${files[0]}"; tail -q -n +2 "${files[@]}"; } > "$exp/detections.csv.tmp"
  mv "$exp/detections.csv.tmp" "$exp/detections.csv"
  echo "  $(($(wc -l < "$exp/detections.csv") - 1)) detections"
  wrote "$exp/detections.csv"
}

stage_5() {  # evaluate: Table-2-style report
  local thresholds=()
  for g in "${gestures[@]}"; do thresholds+=("$exp/threshold_$g.json"); done
  steps evaluate "$corpus" --detections "$exp/detections.csv" --thresholds "${thresholds[@]}" \
    --region "$region" --out "$exp/report.md"
  wrote "$exp/report.md" "$exp/report.csv"
}

# reuse_sibling_model STAGE DIR: copy a sibling exp's DIR/model.pt when its stage STAGE trained it
# on the same inputs (DIR/inputs.id), so each region trains one model
reuse_sibling_model() {
  local stage=$1 sub=$2 g sib
  for g in $dbn_gestures; do
    sib=$(sibling_exp "$g")
    if [ -n "$sib" ] && [ "$sib" != "$exp" ] && [ -f "$sib/.done/$stage" ] &&
       cmp -s "$sib/$sub/inputs.id" "$exp/$sub/inputs.id"; then
      cp "$sib/$sub/model.pt" "$exp/$sub/model.pt"
      echo "  $sib/$sub/model.pt was trained on the same inputs; copied it"
      return 0
    fi
  done
  return 1
}

stage_6() {  # train_dbn: on the detections of every gesture of the region (dbn_gestures)
  no_speech && return 0
  need_cli train-dbn
  local g sib files=() dir=$exp/dbn
  rm -rf "$dir"
  mkdir -p "$dir"
  : > "$dir/sources.txt"
  for g in $dbn_gestures; do
    if [[ " ${gestures[*]} " == *" $g "* ]]; then
      files+=("$exp/detections_$g.csv")
    else
      sib=$(sibling_exp "$g")
      if [ -n "$sib" ] && [ -f "$sib/.done/4" ] && [ -f "$sib/detections_$g.csv" ] &&
         cmp -s "$sib/corpus.id" "$exp/corpus.id"; then
        files+=("$sib/detections_$g.csv")
      else  # no sibling run on this corpus: retrieve the gesture here, with this recipe's settings
        echo "  no '$g' recipe run on this corpus (looked in ${sib:-nowhere}); retrieving $g here"
        steps tune "$corpus" "${retrieval_opts[@]}" --gesture "$g" \
          --truth "$corpus/truth.csv" --policy "$threshold" --folds "$threshold_folds" --out "$dir/threshold_$g.json"
        retrieve_command "$g" "$dir/detections_$g.csv" "$dir/threshold_$g.json"
        batch "${retrieve_cmd[@]}"
        files+=("$dir/detections_$g.csv")
      fi
    fi
    echo "$g ${files[-1]}" >> "$dir/sources.txt"
  done
  local train=$corpus held=""
  if [ "$dbn_holdout" != none ]; then
    held=$(synthesis_session "$dbn_holdout")
    # the training corpus: links to every file of the corpus but the held-out session's
    mkdir -p "$dir/train_corpus"
    for f in "$corpus"/*; do
      case "$(basename "$f")" in "$held".*) ;; *) ln -s "$f" "$dir/train_corpus/";; esac
    done
    train=$dir/train_corpus
    echo "$held" > "$dir/holdout.txt"
    echo "  held out $held (its speech drives stage 7)"
  fi
  # one detections file, without the held-out session
  { head -n 1 "${files[0]}"; tail -q -n +2 "${files[@]}" | { grep -v "^$held," || true; }; } > "$dir/detections.csv"
  # the same inputs give the same model: take a sibling's instead of training it again
  local structure=()  # dbn_exclusive states per gesture (0: all shared, the paper's), their mean prior, deltas
  [ "$dbn_exclusive" != 0 ] && structure+=(--exclusive "$dbn_exclusive" --mean-prior "$dbn_mean_prior")
  [ "$dbn_deltas" = true ] && structure+=(--deltas)
  { cat "$dir/detections.csv"; (cd "$train" && ls)
    echo "$region $dbn_states $dbn_iterations $dbn_covariance $dbn_seed ${structure[*]}"
  } | sha1sum | cut -c1-16 > "$dir/inputs.id"
  reuse_sibling_model 6 dbn || true
  if [ ! -f "$dir/model.pt" ]; then
    tg train-dbn "$train" --detections "$dir/detections.csv" --region "$region" --states "$dbn_states" \
      --max-iter "$dbn_iterations" --covariance "$dbn_covariance" --seed "$dbn_seed" "${structure[@]}" --quiet \
      --out "$dir/model.pt"
  fi
  wrote "$dir/sources.txt" "$dir/detections.csv" "$dir/model.pt"
}

stage_7() {  # synthesize: from the held-out session's speech, with (and without) the gesture constraint
  no_speech && return 0
  need_cli synthesize
  local dir=$exp/synth session c constraints=("${gestures[@]}")
  [ "$synth_baseline" = true ] && constraints+=(none)
  rm -rf "$dir"
  mkdir -p "$dir"
  # the held-out session (stage 6), else (dbn_holdout: none) a session the DBN was trained on
  if [ -f "$exp/dbn/holdout.txt" ]; then session=$(cat "$exp/dbn/holdout.txt"); else session=$(synthesis_session auto); fi
  local cmds=(synth-inputs "$corpus" --session "$session" --seconds "$synth_seconds" --out "$dir")
  for c in "${constraints[@]}"; do
    cmds+=(--- torchgesture synthesize --model "$exp/dbn/model.pt" --audio "$dir/speech.wav" --constraint "$c"
           --out "$dir/$c.npz")
  done
  batch "${cmds[@]}"
  for c in "${constraints[@]}"; do wrote "$dir/$c.npz"; done
  wrote "$dir/speech.wav" "$dir/recorded.npz"
}

stage_8() {  # render: previews of the best detections, and the synthesized clip with its speech
  need_cli render
  local dir=$exp/render motion audio labels title i=0 c out cmds=() opts=(--size "$render_size" --no-progress)
  [ "$render_fps" = auto ] || opts+=(--fps "$render_fps")
  rm -rf "$dir"
  mkdir -p "$dir"
  steps clips "$corpus" --detections "$exp/detections.csv" --count "$render_examples" --pad "$render_pad" \
    --out "$dir/clips"
  while IFS=$'\t' read -r motion audio labels title; do
    i=$((i + 1))
    out=$dir/detection_$(printf %02d $i).mp4
    [ "$audio" = - ] && audio=
    cmds+=(torchgesture render "$motion" ${audio:+--audio "$audio"} --labels "$labels" --titles "$title" "${opts[@]}"
           --out "$out" ---)
  done < "$dir/clips/clips.tsv"
  if [ "$corpus_speech" = true ]; then
    for c in "${gestures[@]}"; do
      cmds+=(torchgesture render "$exp/synth/recorded.npz" "$exp/synth/$c.npz" --audio "$exp/synth/speech.wav"
             --titles "recorded,synthesized ($c)" "${opts[@]}" --out "$dir/synthesized_$c.mp4" ---)
    done
  fi
  [ ${#cmds[@]} -eq 0 ] || batch "${cmds[@]}"
  for f in "$dir"/*.mp4; do if [ -f "$f" ]; then wrote "$f"; fi; done
}

stage_9() {  # analyze: the region's gestures against the discourse functions (the paper's Figures 5-6)
  no_speech && return 0
  need_cli analyze
  local files=()
  # every gesture of the region, as gathered for the DBN (stage 6)
  while read -r _ f; do files+=("$f"); done < "$exp/dbn/sources.txt"
  tg analyze "$corpus" --detections "${files[@]}" --tier "$analyze_tier" --truth "$corpus/truth.csv" \
    --regions "$region" --permutations "$analyze_permutations" --thumbnails "$analyze_thumbnails" \
    --no-progress --out "$exp/analysis"
  wrote "$exp/analysis/report.html"
}

stage_10() {  # train_generator: the Lightning GRU on stage 6's detections and training corpus, then
              # synthesis from stage 7's held-out speech, compared with the DBN's
  no_speech && return 0
  need_cli train-generator
  local dir=$exp/gru out=$exp/gru_synth train=$corpus g c constraints=("${gestures[@]}")
  [ "$synth_baseline" = true ] && constraints+=(none)
  [ -d "$exp/dbn/train_corpus" ] && train=$exp/dbn/train_corpus
  rm -rf "$dir" "$out"
  mkdir -p "$dir" "$out"
  # the same inputs give the same model: take a sibling's instead of training it again
  { cat "$exp/dbn/inputs.id"; echo "$gru_hidden $gru_layers $gru_epochs $gru_patience $gru_chunk_seconds $gru_seed"
  } | sha1sum | cut -c1-16 > "$dir/inputs.id"
  reuse_sibling_model 10 gru || true
  local cmds=()
  if [ ! -f "$dir/model.pt" ]; then
    cmds+=(torchgesture train-generator "$train" --detections "$exp/dbn/detections.csv" --region "$region"
           --hidden "$gru_hidden" --layers "$gru_layers" --epochs "$gru_epochs" --patience "$gru_patience"
           --chunk-seconds "$gru_chunk_seconds" --seed "$gru_seed" --quiet --out "$dir/model.pt" ---)
  fi
  local motions=("recorded=$exp/synth/recorded.npz")
  for c in "${constraints[@]}"; do
    cmds+=(torchgesture synthesize --model "$dir/model.pt" --audio "$exp/synth/speech.wav" --constraint "$c"
           --out "$out/$c.npz" ---)
    motions+=("dbn:$c=$exp/synth/$c.npz" "gru:$c=$out/$c.npz")
  done
  local thresholds=()
  for g in "${gestures[@]}"; do thresholds+=("$exp/threshold_$g.json"); done
  cmds+=(compare-synth "$corpus" "${retrieval_opts[@]}" --gesture "${gestures[@]}" --thresholds "${thresholds[@]}"
         --motion "${motions[@]}" --out "$out/compare.json")
  batch "${cmds[@]}"
  wrote "$dir/inputs.id" "$dir/model.pt"
  for c in "${constraints[@]}"; do wrote "$out/$c.npz"; done
  wrote "$out/compare.json"
}

stage_11() {  # learned_retrieval: plain vs learned retrieval (frame encoders trained from the examples)
  rm -rf "$exp/learned_retrieval"
  steps learned-retrieval "$corpus" "${retrieval_opts[@]}" --gesture "${gestures[@]}" --truth "$corpus/truth.csv" \
    --folds "$threshold_folds" --steps "$encoder_steps" --dim "$encoder_dim" --encoder-sigma "$encoder_sigma" \
    --gamma "$encoder_gamma" --temperature "$encoder_temperature" --seed "$encoder_seed" \
    --encoders "$encoder_count" --raw-weight "$encoder_raw_weight" --encoder-contrast "$encoder_contrast" \
    --out "$exp/learned_retrieval/{gesture}"
  local g e  # not k: wrote() reads the stage number from k
  for g in "${gestures[@]}"; do
    wrote "$exp/learned_retrieval/$g.json"
    for ((e = 0; e < encoder_count; e++)); do wrote "$exp/learned_retrieval/${g}_encoder_$e.pt"; done
  done
}

# ---------------------------------------------------------------------------- driver
echo "$recipe: conf $conf, exp $exp, corpus $corpus"
if [ "$stop_stage" -ge 4 ] && [ "$stage" -le 6 ]; then check_retrieve_settings; fi
mkdir -p "$exp/.done"
last=$(( ${#stage_names[@]} - 1 ))
[ "$stop_stage" -le "$last" ] || stop_stage=$last
for ((k = stage; k <= stop_stage; k++)); do
  marker=$exp/.done/$k
  if ! $stage_given && [ -f "$marker" ] && [ "$(head -n 1 "$marker")" = "${stage_hash[k]}" ]; then
    echo "stage $k ${stage_names[k]}: done already, skipping (--stage $k reruns it)"
    continue
  fi
  for d in ${stage_deps[k]}; do
    if [ "$d" -lt "$stage" ] && { [ ! -f "$exp/.done/$d" ] || [ "$(head -n 1 "$exp/.done/$d")" != "${stage_hash[d]}" ]; }; then
      echo "$0: stage $k needs stage $d, which is not done for this configuration; run with --stage $d" >&2
      exit 1
    fi
  done
  echo "stage $k ${stage_names[k]}"
  for ((j = k; j <= last; j++)); do rm -f "$exp/.done/$j"; done
  echo "${stage_hash[k]}" > "$exp/.done/$k.tmp"
  start_s=$SECONDS
  mkdir -p "$exp/log"
  "stage_$k" 2>&1 | tee "$exp/log/stage_$k.log"
  echo "  ($((SECONDS - start_s)) s)"
  echo "seconds $((SECONDS - start_s))" >> "$exp/.done/$k.tmp"
  mv "$exp/.done/$k.tmp" "$marker"
done
