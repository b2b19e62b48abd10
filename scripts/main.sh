#!/usr/bin/env bash
# Quick start 1: install what is missing, then run the main job on its default
# configuration. Extra arguments go to experiments.train_mjx (try --help).
source "$(dirname "${BASH_SOURCE[0]}")/_bootstrap.sh"
exec python -m experiments.train_mjx "$@"
