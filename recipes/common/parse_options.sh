# Kaldi-style option parsing for recipes/<name>/run.sh (sourced by stages.sh; not executable).
#
#   run.sh [--stage N] [--stop-stage M] [--conf FILE] [--exp DIR] [--data DIR] [--key value ...]
#
# Options are "--name value" or "--name=value"; dashes in a name stand for underscores. The
# driver options below set shell variables of the same name; every other option is a
# configuration override ("--dbn-states 8" sets the YAML key dbn_states) handed to config.py,
# which rejects keys the recipe's conf/default.yaml does not have. Sets:
#   stage stop_stage conf exp data  (driver options; stage_given=true when --stage was passed)
#   config_overrides                (array of KEY=VALUE)

config_overrides=()
stage_given=false

_die_usage() {
  echo "$0: $1" >&2
  echo "run '$0 --help' for the options" >&2
  exit 1
}

while [ $# -gt 0 ]; do
  case "$1" in
    -h|--help)
      printf '%s\n' "${help_message:-usage: $0 [--stage N] [--stop-stage M] [--conf FILE] [--key value ...]}"
      exit 0 ;;
    --*=*) _name=${1%%=*}; _value=${1#*=}; shift ;;
    --?*)
      [ $# -ge 2 ] || _die_usage "option $1 needs a value"
      _name=$1; _value=$2; shift 2 ;;
    *) _die_usage "unexpected argument '$1' (options are --name value)" ;;
  esac
  _var=${_name#--}
  _var=${_var//-/_}
  case "$_var" in
    stage|stop_stage)
      [[ "$_value" =~ ^[0-9]+$ ]] || _die_usage "--${_var//_/-} expects a stage number, got '$_value'"
      printf -v "$_var" '%s' "$_value"
      if [ "$_var" = stage ]; then stage_given=true; fi ;;
    conf|exp|data)
      [ -n "$_value" ] || _die_usage "--$_var expects a path"
      printf -v "$_var" '%s' "$_value" ;;
    *) config_overrides+=("$_var=$_value") ;;
  esac
done
unset _name _value _var
