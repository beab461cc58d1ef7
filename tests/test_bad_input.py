"""Every command, given bad input, ends in one line on stderr that names the problem and the
file or option, exits non-zero, prints no traceback and leaves nothing behind.

Each case runs `python -m gammapilot` in its own process (what a user sees, including
anything printed before the error). The processes run two at a time in a module fixture;
each case is then its own test.
"""

from __future__ import annotations

import concurrent.futures as cf
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import safetensors.numpy

from gammapilot.contract.spec import example_observation
from tests.onnx_fixtures import write_policy_model
from tests.synthetic_h5 import write_synthetic

ROOT = Path(__file__).resolve().parents[1]
# The module fixture runs every case (over a hundred processes, two at a time) inside the first
# test's setup: on a loaded 2-core machine that passes the suite's 600 s per test. Each
# process keeps its own 600 s bound.
pytestmark = pytest.mark.timeout(1800)
ADIR = "adir"  # a folder in each case's working folder, where a file belongs

# (id, argv with {placeholders} for the fixture's files, the expected part of the one line,
#  paths relative to the working folder that must not exist afterwards)
CASES = [
    ("serve-listen-not-an-endpoint",
     "serve --model {onnx} --listen foo --metrics-port 0",
     "--listen: 'foo' is not a Zenoh endpoint (expected <protocol>/<address>", ()),
    ("serve-connect-port-out-of-range",
     "serve --model {onnx} --connect tcp/127.0.0.1:70000 --metrics-port 0",
     "--connect: 'tcp/127.0.0.1:70000' needs host:port with a port in 0..65535", ()),
    ("serve-metrics-port-out-of-range", "serve --model {onnx} --metrics-port 99999",
     "--metrics-port: must be in 0..65535, got 99999", ()),
    ("serve-metrics-port-not-a-number", "serve --model {onnx} --metrics-port abc",
     "argument --metrics-port: invalid int value: 'abc'", ()),
    ("serve-model-is-a-folder", "serve --model {folder} --metrics-port 0",
     "is a folder; give the .onnx file", ()),
    ("serve-model-missing", "serve --model {tmp}/absent.onnx --metrics-port 0",
     "absent.onnx does not exist", ()),
    ("serve-model-not-onnx", "serve --model {junk_onnx} --metrics-port 0",
     "junk.onnx is not a loadable ONNX model", ()),
    ("serve-workers-zero", "serve --model {onnx} --workers 0 --metrics-port 0",
     "--workers: must be >= 1, got 0", ()),
    ("serve-namespace-with-slash", "serve --model {onnx} --namespace a/b --metrics-port 0",
     "--namespace: 'a/b' must be 1-64 characters", ()),
    ("serve-queue-delay-too-long", "serve --model {onnx} --max-queue-delay-ms 5000",
     "--max-queue-delay-ms: must be in [0, 1000], got 5000.0", ()),
    ("health-connect-not-an-endpoint", "health --connect foo",
     "--connect: 'foo' is not a Zenoh endpoint", ()),
    ("health-negative-timeout", "health --timeout -1", "--timeout: must be > 0, got -1.0", ()),
    ("metrics-connect-not-an-endpoint", "metrics --connect foo --timeout-s 2",
     "--connect: 'foo' is not a Zenoh endpoint", ("runs",)),
    ("metrics-listen-without-port", "metrics --listen tcp/127.0.0.1 --timeout-s 2",
     "--listen: 'tcp/127.0.0.1' needs host:port", ("runs",)),
    ("metrics-negative-expect", "metrics --expect -1 --timeout-s -5",
     "--expect: must be >= 0, got -1", ("runs",)),
    ("metrics-negative-timeout", "metrics --timeout-s -5", "--timeout-s: must be > 0, got -5.0",
     ("runs",)),
    ("metrics-zero-footprint", "metrics --footprint-radius-cm 0",
     "--footprint-radius-cm: must be > 0, got 0.0", ("runs",)),
    ("scene-mesh-is-a-png", "scene show --mesh {png_stl} --cache-dir c --out s.png",
     "png.stl: holds a PNG image, not a mesh", ("s.png",)),
    ("scene-family-unknown", "scene family spleen --out fam",
     "argument NAME: invalid choice: 'spleen' (choose from 'liver', 'bowel', 'wall')", ("fam",)),
    ("scene-mesh-missing", "scene show --mesh absent.stl --cache-dir c --out s.png",
     "--mesh absent.stl: mesh file not found", ("s.png",)),
    ("scene-mesh-unknown-format", "scene show --mesh {txt} --cache-dir c --out s.png",
     "unsupported mesh format '.txt'", ("s.png",)),
    ("scene-mesh-without-faces", "scene show --mesh {junk_stl} --cache-dir c --out s.png",
     "junk.stl: mesh has no faces", ("s.png",)),
    ("scene-scale-without-mesh", "scene show --scale 2 --cache-dir c --out s.png",
     "--scale given without --mesh FILE", ("s.png",)),
    ("scene-index-out-of-range", "scene show --scene 9 --cache-dir c --out s.png",
     "--scene: built-in scenes are 0..4, got 9", ("s.png",)),
    ("scene-image-too-small", "scene show --width 4 --cache-dir c --out s.png",
     "--width: must be >= 8 px, got 4", ("s.png",)),
    ("generate-scene-out-of-range", "generate --n-demos 2 --scenes 9 --out s.h5",
     "--scenes: built-in scenes are 0..4, got 9", ("s.h5", "s.h5.parts")),
    ("generate-image-size-zero", "generate --n-demos 2 --scenes 4 --image-size 0 --out s.h5",
     "--image-size: must be >= 8 px, got 0", ("s.h5", "s.h5.parts")),
    ("generate-bad-shard", "generate --n-demos 2 --shard 3/2 --out s.h5",
     "--shard: need 0 <= i < n, got '3/2'", ("s.h5", "s.h5.parts")),
    ("generate-workers-zero", "generate --n-demos 2 --workers 0 --out s.h5",
     "--workers: must be >= 1, got 0", ("s.h5", "s.h5.parts")),
    ("generate-refine-without-counts",
     "generate --n-demos 2 --refine cross --no-counts --out s.h5",
     "--refine: the second look decides from the counts; drop --no-counts",
     ("s.h5", "s.h5.parts")),
    ("generate-unknown-split", "generate --n-demos 2 --splits train,tset --out s.h5",
     "--splits: a comma list of train, valid, test, got 'train,tset'", ("s.h5", "s.h5.parts")),
    ("merge-missing-shard-file", "generate merge {tmp}/absent.h5 --out m.h5",
     "absent.h5: shard file not found", ("m.h5",)),
    ("merge-corrupt-file", "generate merge {corrupt_h5} --out m.h5",
     "corrupt.h5: not a readable HDF5 file", ("m.h5",)),
    ("merge-nothing", "generate merge --out m.h5", "merge: give the shard files to join",
     ("m.h5",)),
    ("train-corrupt-hdf5", "train {corrupt_h5} --config tiny --out r",
     "corrupt.h5: not a readable HDF5 file (file signature not found)", ("r",)),
    ("train-missing-dataset", "train absent.h5 --config tiny --out r",
     "absent.h5: dataset file not found", ("r",)),
    ("train-zero-epochs", "train {corrupt_h5} --config tiny --epochs 0 --out r",
     "--epochs: must be >= 1, got 0", ("r",)),
    ("train-unknown-set-field", "train {corrupt_h5} --config tiny --set train.nope=1 --out r",
     "--set train.nope: no such config field", ("r",)),
    ("evaluate-not-a-run", "evaluate {folder}", "folder: not a checkpoint folder", ()),
    ("export-not-a-run", "export nothere --out x.onnx",
     "nothere: not a checkpoint folder or a run directory", ("x.onnx",)),
    ("export-zero-samples", "export nothere --samples 0 --out x.onnx",
     "--samples must be >= 1, got 0", ("x.onnx",)),
    ("rollout-unknown-policy", "rollout --policy foo", "--policy: unknown ['foo']", ()),
    ("rollout-scene-out-of-range", "rollout --policy zero --no-references --scene 7",
     "--scene: built-in scenes are 0..4, got 7", ()),
    ("rollout-scene-is-a-png", "rollout --policy zero --no-references --scene {png_stl}",
     "png.stl: holds a PNG image, not a mesh", ()),
    ("rollout-connect-not-an-endpoint",
     "rollout --policy zero --no-references --episodes 1 --connect foo",
     "--connect: 'foo' is not a Zenoh endpoint", ()),
    ("rollout-negative-wait", "rollout --policy zero --wait-metrics-s -1",
     "--wait-metrics-s: must be >= 0, got -1", ()),
    ("rollout-image-too-small", "rollout --policy zero --no-references --image-size 4",
     "--image-size: must be >= 8 px, got 4", ()),
    ("rollout-without-a-telemetry-subscriber",
     "rollout --policy zero --no-references --episodes 1 --connect tcp/127.0.0.1:1 "
     "--wait-metrics-s 0.2 --require-metrics",
     "--require-metrics: no telemetry subscriber on gammapilot/default/rollout/", ()),
    ("rollout-label-of-a-reference", "rollout --label expert",
     "--label: 'expert' is a reference policy's name", ()),
    ("wire-check-missing-file", "wire check absent.safetensors",
     "absent.safetensors: message file not found", ()),
    ("wire-example-zero-batch", "wire example --batch 0 --out-dir w",
     "--batch must be >= 1, got 0", ("w",)),
    ("spec-zero-height", "spec --height 0", "--height: must be >= 1, got 0", ()),
    ("dagger-missing-dataset", "dagger absent.h5 --init nothere",
     "absent.h5: dataset file not found", ()),
    # ranges named by the flag, not the config field it fills
    ("generate-zero-demos", "generate --n-demos 0 --out s.h5",
     "--n-demos: must be >= 1, got 0", ("s.h5", "s.h5.parts")),
    ("generate-zero-rate", "generate --rate-hz 0 --out s.h5", "--rate-hz: must be > 0, got 0",
     ("s.h5", "s.h5.parts")),
    ("generate-negative-preview", "generate --preview -1 --out s.h5",
     "--preview: must be >= 0, got -1", ("s.h5", "s.h5.parts")),
    ("generate-output-as-an-action", "generate s.h5",
     "argument action: invalid choice: 's.h5' (choose from 'merge')", ("s.h5",)),
    ("generate-scale-without-mesh", "generate --scale 0.001 --out s.h5",
     "--scale given without --mesh FILE", ("s.h5", "s.h5.parts")),
    ("merge-incomplete-shard-set", "generate merge {shard0} {shard2} --out m.h5",
     "incomplete: shard 1/3 missing", ("m.h5",)),
    ("rollout-done-threshold-above-one", "rollout --policy zero --done-threshold 1.5",
     "--done-threshold: must be in (0, 1], got 1.5", ()),
    ("rollout-zero-done-ticks", "rollout --policy zero --done-ticks 0",
     "--done-ticks: must be an integer >= 1, got 0", ()),
    ("rollout-tilt-limit-past-90", "rollout --policy zero --orientation limit --tilt-limit-deg 95",
     "--tilt-limit-deg: must be in (0, 90), got 95.0", ()),
    ("rollout-zero-episodes", "rollout --policy zero --no-references --episodes 0",
     "--episodes: must be >= 1, got 0", ()),
    ("rollout-zero-timeout", "rollout --policy zero --no-references --timeout-s 0",
     "--timeout-s: must be > 0, got 0", ()),
    ("rollout-scale-without-mesh", "rollout --policy zero --no-references --scale 2",
     "--scale given without --mesh FILE", ()),
    ("rollout-mesh-missing", "rollout --policy zero --no-references --mesh absent.ply",
     "--mesh absent.ply: mesh file not found", ()),
    ("rollout-zero-workers", "rollout --policy zero --no-references --workers 0",
     "--workers: must be >= 1, got 0", ()),
    ("rollout-perturb-unknown-field",
     "rollout --policy zero --no-references --perturb depth_nois_mm=1",
     "--perturb depth_nois_mm=1: unknown field 'depth_nois_mm'", ()),
    ("rollout-perturb-share-of-one", "rollout --policy zero --no-references --perturb drop_rate=1",
     "--perturb: drop_rate: a share, must be < 1, got 1.0", ()),
    ("rollout-refine-set-unknown-field",
     "rollout --policy expert --no-references --refine gain --refine-set search_pases=0",
     "--refine-set search_pases: no such refine setting", ()),
    ("rollout-refine-set-a-word-for-a-number",
     "rollout --policy expert --no-references --refine gain --refine-set search_lr=x",
     '--refine-set search_lr: expected a number, got "x"', ()),
    ("rollout-handoff-without-refine", "rollout --policy expert --no-references --handoff",
     "--handoff: the planner's second looks are --refine's moves; give --refine gain", ()),
    ("rollout-handoff-set-without-handoff",
     "rollout --policy expert --no-references --refine gain --handoff-set open_lr=9",
     "--handoff-set: the settings are the hand-off's; add --handoff", ()),
    ("rollout-posterior-without-counts",
     "rollout --policy expert --no-references --posterior --no-counts",
     "--posterior: it is updated from the counts; drop --no-counts", ()),
    ("generate-posterior-without-counts", "generate --posterior --no-counts --out s.h5",
     "--posterior: it is made from the counts; drop --no-counts", ("s.h5",)),
    ("generate-refine-set-inside-the-safety-filter",
     "generate --refine gain --refine-set near_standoff_m=0.005 --out s.h5",
     "--refine-set: near_standoff_m: at least the safety filter's 0.01 m", ("s.h5",)),
    ("health-negative-wait", "health --wait -1", "--wait: must be >= 0, got -1.0", ()),
    ("router-listen-not-an-endpoint", "router --listen foo",
     "--listen: 'foo' is not a Zenoh endpoint", ()),
    ("spec-zero-horizon", "spec --horizon 0", "--horizon: must be >= 1, got 0", ()),
    ("wire-check-not-safetensors", "wire check {txt}", "notes.txt", ()),
    # a trained run and its datasets
    ("train-resume-on-another-dataset", "train {other_h5} --config tiny --epochs 1 --out {run} "
     "--resume", "--resume: ", ()),
    ("train-into-a-finished-run", "train {h5} --config tiny --out {run}",
     "already holds checkpoints; pass --resume or another --out", ()),
    ("train-resume-of-nothing", "train {h5} --config tiny --out r --resume",
     "--resume: r/checkpoints/last.json not found", ("r",)),
    ("train-scene-not-in-the-file", "train {h5} --config tiny --scenes nope --out r",
     "scene 'nope' is not in", ("r",)),
    ("train-set-without-a-value", "train {h5} --config tiny --set train.epochs --out r",
     "--set: expected KEY=VALUE, got 'train.epochs'", ("r",)),
    ("train-set-a-word-for-a-number", "train {h5} --config tiny --set train.epochs=x --out r",
     '--set train.epochs: expected a number, got "x"', ("r",)),
    ("train-validate-every-zero",
     "train {h5} --config tiny --set train.validate_every=0 --out r",
     "validate_every: an integer >= 1 (epochs), got 0", ("r",)),
    ("train-init-from-nothing", "train {h5} --config tiny --init-from nothere --out r",
     "nothere: not a checkpoint folder or a run directory", ("r",)),
    ("train-add-train-missing", "train {h5} --config tiny --add-train absent.h5 --out r",
     "absent.h5: dataset file not found", ("r",)),
    ("train-unknown-config", "train {h5} --config huge --out r",
     "--config: unknown preset 'huge'", ("r",)),
    ("train-zero-max-demos", "train {h5} --config tiny --max-demos 0 --out r",
     "--max-demos: must be >= 1, got 0", ("r",)),
    ("train-negative-probe-crop", "train {h5} --config tiny --probe-crop-cm -1 --out r",
     "--probe-crop-cm: must be >= 0, got -1.0", ("r",)),
    ("evaluate-data-missing", "evaluate {run} --data absent.h5 --out e",
     "absent.h5: dataset file not found (pass --data)", ("e",)),
    ("evaluate-data-corrupt", "evaluate {run} --data {corrupt_h5} --out e",
     "corrupt.h5: not a readable HDF5 file", ("e",)),
    ("evaluate-zero-max-demos", "evaluate {run} --max-demos 0 --out e",
     "--max-demos: must be >= 1, got 0", ("e",)),
    ("export-eval-json-missing", "export {run} --eval-json absent.json --out x.onnx",
     "--eval-json: absent.json not found", ("x.onnx",)),
    ("export-eval-json-not-json", "export {run} --eval-json {txt} --out x.onnx",
     "notes.txt is not JSON", ("x.onnx",)),
    ("dagger-init-not-a-run", "dagger {h5} --init nothere --out d",
     "--init nothere: not a training run directory", ("d",)),
    # output paths, checked before any work (ADIR: a folder in each case's working folder)
    ("generate-out-is-a-folder", "generate --n-demos 1 --out adir",
     "--out adir: is a folder; give the file to write", ("adir.parts", "adir/demo_0.h5")),
    ("generate-out-inside-a-file", "generate --n-demos 1 --out {txt}/s.h5",
     "--out TMP/notes.txt/s.h5: TMP/notes.txt is a file, not a folder", ()),
    ("merge-out-is-a-folder", "generate merge {shard0} --out adir",
     "--out adir: is a folder; give the file to write", ()),
    ("scene-out-is-a-folder", "scene show --cache-dir c --out adir",
     "--out adir: is a folder; give the file to write", ("c",)),
    ("scene-cache-dir-is-a-file", "scene show --cache-dir {txt} --out s.png",
     "--cache-dir TMP/notes.txt: is a file, not a folder", ("s.png",)),
    ("view-out-is-a-folder", "view {h5} --out adir",
     "--out adir: is a folder; give the file to write", ()),
    ("export-out-is-a-folder", "export {run} --out adir",
     "--out adir: is a folder; give the file to write", ()),
    ("train-out-is-a-file", "train {h5} --config tiny --out {txt}",
     "--out TMP/notes.txt: is a file, not a folder", ()),
    ("evaluate-out-is-a-file", "evaluate {run} --out {txt}",
     "--out TMP/notes.txt: is a file, not a folder", ()),
    ("dagger-out-is-a-file", "dagger {h5} --init {run} --out {txt}",
     "--out TMP/notes.txt: is a file, not a folder", ()),
    ("dagger-perturb-negative-lag", "dagger {h5} --init {run} --out d --perturb pose_lag_ticks=-1",
     "--perturb: pose_lag_ticks: must be >= 0, got -1.0", ("d",)),
    ("metrics-out-dir-is-a-file", "metrics --out-dir {txt} --timeout-s 2",
     "--out-dir TMP/notes.txt: is a file, not a folder", ("runs",)),
    ("metrics-rrd-is-a-folder", "metrics --rrd adir --timeout-s 2",
     "--rrd adir: is a folder; give the file to write", ("runs",)),
    ("wire-example-out-dir-is-a-file", "wire example --out-dir {txt}",
     "--out-dir TMP/notes.txt: is a file, not a folder", ()),
    # recipe files, the pipeline and the closed-loop evaluation
    ("train-recipe-file-missing", "train {h5} --config nothere.toml --out r",
     "--config nothere.toml: no such file", ("r",)),
    ("train-recipe-not-toml", "train {h5} --config {txt} --out r",
     "a recipe file ends in .toml or .json", ("r",)),
    ("pipeline-recipe-missing", "pipeline nothere.toml --out p",
     "recipe nothere.toml: no such file", ("p",)),
    ("pipeline-recipe-is-a-folder", "pipeline {folder} --out p",
     "is a folder; give the .toml file", ("p",)),
    ("pipeline-unknown-step", "pipeline nothere.toml --steps generate,tran --out p",
     "--steps: tran: choose from generate, train, export, evaluate, report", ("p",)),
    ("pipeline-out-is-a-file", "pipeline --out {txt}",
     "--out TMP/notes.txt: exists and is not a folder", ()),
    # the LeRobot dataset
    ("dataset-export-missing", "dataset export absent.h5 --out lr",
     "absent.h5: dataset file not found", ("lr",)),
    ("dataset-export-into-a-full-folder", "dataset export {h5} --out {run}",
     "exists and is not an empty folder; remove it or choose another --out", ()),
    ("dataset-export-unknown-split", "dataset export {h5} --out lr --splits train,tset",
     "--splits: choose from train, valid, test, got 'train,tset'", ("lr",)),
    ("dataset-export-crf-out-of-range", "dataset export {h5} --out lr --crf 99",
     "crf: must be in [0, 63], got 99", ("lr",)),
    ("dataset-import-not-lerobot", "dataset import {folder} --out back.h5",
     "no meta/info.json (a LeRobot dataset has meta/info.json)", ("back.h5",)),
    ("dataset-compare-missing", "dataset compare {h5} absent.h5",
     "absent.h5: dataset file not found", ()),
    ("closed-loop-no-model", "closed-loop --out cl",
     "--model: give at least one model (or --shipped)", ("cl",)),
    ("closed-loop-model-missing", "closed-loop --model m={tmp}/absent.onnx --out cl",
     "--model m: TMP/absent.onnx does not exist", ("cl",)),
    ("closed-loop-bad-stop-rule", "closed-loop --model m={junk_onnx}:never --out cl",
     "--model m: the stop rule must be one of auto, done, motion, both", ("cl",)),
    ("closed-loop-zero-workers", "closed-loop --model m={onnx} --workers 0 --out cl",
     "--workers: must be >= 1, got 0", ("cl",)),
    ("closed-loop-perturb-unknown-level",
     "closed-loop --model m={onnx} --perturb latency:extreme --out cl",
     "--perturb latency:extreme: the level must be one of low, mid, high, got 'extreme'",
     ("cl",)),
    ("closed-loop-unknown-pictures", "closed-loop --model m={onnx} --pictures some --out cl",
     "argument --pictures: invalid choice: 'some'", ("cl",)),
    # sizes bounded above as well as below
    ("scene-image-too-large", "scene show --width 99999 --cache-dir c --out s.png",
     "--width: must be <= 2048 px, got 99999", ("s.png", "c")),
    ("generate-image-size-too-large", "generate --n-demos 1 --image-size 4096 --out s.h5",
     "--image-size: must be <= 2048 px, got 4096", ("s.h5", "s.h5.parts")),
    ("rollout-image-too-large", "rollout --policy zero --no-references --image-size 99999",
     "--image-size: must be <= 2048 px, got 99999", ()),
    ("spec-width-too-large", "spec --width 99999", "--width: must be <= 2048 px, got 99999", ()),
    ("wire-example-height-too-large", "wire example --height 99999 --out-dir w",
     "--height: must be <= 2048 px, got 99999", ("w",)),
    ("wire-example-batch-too-large", "wire example --batch 100000 --out-dir w",
     "--batch 100000: a request of 100000 observations of 128 x 128", ("w",)),
    # the probe's counts (count_rate, wire protocol 3): only beside history, only in protocol 3
    ("wire-example-counts-without-history", "wire example --counts --out-dir w",
     "--counts needs --history L (count_rate has one rate per history entry)", ("w",)),
    ("wire-example-counts-in-protocol-2",
     "wire example --history 4 --counts --protocol 2 --out-dir w",
     "--counts needs protocol 3 (protocol 2 has no count_rate tensor)", ("w",)),
    ("spec-counts-without-history", "spec --counts",
     "--counts needs --history L (count_rate has one rate per history entry)", ()),
    ("wire-check-count-rate-in-protocol-2", "wire check {counts_v2}",
     "invalid request: [unknown_field] count_rate: protocol 2 has no count_rate tensor; send it "
     "in protocol 3", ()),
    ("wire-check-count-rate-without-history", "wire check {counts_alone}",
     "invalid request: [unknown_field] count_rate: count_rate comes only beside history", ()),
    ("wire-check-negative-count-rate", "wire check {counts_negative}",
     "invalid request: [bad_value] count_rate: must be >= 0 counts/s (a count rate), found -",
     ()),
    # ranges named by the flag and the value
    ("scene-negative-fov", "scene show --fov -10 --cache-dir c --out s.png",
     "--fov: must be in (0, 179), got -10", ("s.png", "c")),
    ("scene-zero-distance", "scene show --distance 0 --cache-dir c --out s.png",
     "--distance: must be > 0, got 0", ("s.png", "c")),
    ("train-negative-batch-size", "train {corrupt_h5} --config tiny --batch-size -2 --out r",
     "--batch-size: must be >= 1, got -2", ("r",)),
    # a folder, or nothing, where a file is read
    ("scene-mesh-is-a-folder", "scene show --mesh adir --cache-dir c --out s.png",
     "--mesh adir: is a folder, not a mesh file", ("s.png", "c")),
    ("train-dataset-is-a-folder", "train adir --config tiny --out r",
     "adir: is a folder, not a dataset file", ("r",)),
    ("merge-shard-is-a-folder", "generate merge adir --out m.h5",
     "merge: adir: is a folder, not a shard file", ("m.h5",)),
    ("wire-check-a-folder", "wire check adir", "adir: is a folder, not a message file", ()),
    ("view-dataset-missing", "view nothere.h5 --out x.rrd", "nothere.h5: dataset file not found",
     ("x.rrd",)),
]


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> dict[str, tuple[Path, subprocess.CompletedProcess]]:
    return run_cases(tmp_path_factory.mktemp("bad-input"))


def run_cases(tmp: Path) -> dict[str, tuple[Path, subprocess.CompletedProcess]]:
    """Every case run in its own working folder under `tmp`, two processes at a time."""
    files = {
        "tmp": tmp,
        "onnx": write_policy_model(tmp / "policy.onnx"),
        "folder": tmp / "folder",
        "junk_onnx": tmp / "junk.onnx",
        "png_stl": tmp / "png.stl",
        "junk_stl": tmp / "junk.stl",
        "txt": tmp / "notes.txt",
        "corrupt_h5": tmp / "corrupt.h5",
    }
    files["folder"].mkdir()
    files["junk_onnx"].write_bytes(b"not an onnx model\n")
    files["png_stl"].write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(200))  # a PNG renamed
    files["junk_stl"].write_bytes(b"\x00\x01 not a mesh " * 20)
    files["txt"].write_text("a text file\n")
    files["corrupt_h5"].write_bytes(b"not hdf5 at all\n" * 10)
    for key, protocol, change in (
            ("counts_v2", "2", lambda o: o),  # count_rate is protocol 3's
            ("counts_alone", "3", lambda o: {k: v for k, v in o.items() if k != "history"}),
            ("counts_negative", "3", lambda o: {**o, "count_rate": -o["count_rate"]})):
        obs = change(example_observation(1, 8, 8, history_length=2, counts=True))
        files[key] = tmp / f"{key.replace('_', '-')}.safetensors"
        files[key].write_bytes(safetensors.numpy.save(
            obs, metadata={"protocol": protocol, "kind": "request", "request_id": "bad"}))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    env.pop("GAMMAPILOT_DEBUG", None)

    def gammapilot(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
        """One process; a case that hangs fails alone (exit 124), not the whole module."""
        try:
            return subprocess.run([sys.executable, "-m", "gammapilot", *argv], cwd=cwd,
                                  env=env, capture_output=True, text=True, timeout=600)
        except subprocess.TimeoutExpired:
            return subprocess.CompletedProcess(argv, 124, "", "timed out after 600 s")

    def shard(i: int) -> Path:  # two shards of three: shard 1/3 missing
        out = tmp / f"shard{i}.h5"
        proc = gammapilot(["generate", "--n-demos", "3", "--scenes", "0", "--image-size", "16",
                           "--shard", f"{i}/3", "--preview", "0", "--out", str(out)], tmp)
        assert proc.returncode == 0, proc.stderr
        return out

    def trained_run() -> Path:  # a tiny run of one epoch, and a second dataset
        files["h5"] = write_synthetic(tmp / "demos.h5", n_demos=6, steps=12, size=32, seed=1)
        files["other_h5"] = write_synthetic(tmp / "other.h5", n_demos=6, steps=12, size=32,
                                            seed=2)
        run = tmp / "run"
        proc = gammapilot(["train", str(files["h5"]), "--config", "tiny", "--epochs", "1",
                           "--threads", "1", "--out", str(run)], tmp)
        assert proc.returncode == 0, proc.stderr
        return run

    with cf.ThreadPoolExecutor(2) as pool:
        made = {"shard0": pool.submit(shard, 0), "shard2": pool.submit(shard, 2),
                "run": pool.submit(trained_run)}
        files.update({k: f.result() for k, f in made.items()})

    def run(case) -> tuple[Path, subprocess.CompletedProcess]:
        name, argv = case[0], case[1].format(**files).split()
        cwd = tmp / "cwd" / name
        (cwd / ADIR).mkdir(parents=True)
        return cwd, gammapilot(argv, cwd)

    with cf.ThreadPoolExecutor(2) as pool:
        return dict(zip((c[0] for c in CASES), pool.map(run, CASES), strict=True))


@pytest.mark.parametrize(("name", "argv", "expected", "absent"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_ends_in_one_line_naming_the_problem(results, name, argv, expected, absent):
    cwd, proc = results[name]
    command = argv.split()[0]
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr + proc.stdout
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    # the command's, or its action's when the action's own parser refuses (scene family NAME)
    assert re.match(rf"gammapilot {command}( [a-z]+)?: error: ", lines[0]), lines[0]
    assert expected.replace("TMP", str(cwd.parent.parent)) in lines[0]
    assert [p for p in absent if (cwd / p).exists()] == []
    left = sorted(p.name for p in cwd.iterdir() if p.name != ADIR)
    assert left == [], f"left behind in the working folder: {left}"
    assert list((cwd / ADIR).iterdir()) == []


def test_a_closed_stdout_ends_quietly():
    """`gammapilot spec | head -c 10`: the reader has gone before the command writes; it ends
    with no message, exit 141 (128 + SIGPIPE, as a command killed by SIGPIPE)."""
    read, write = os.pipe()
    os.close(read)
    try:
        proc = subprocess.run([sys.executable, "-m", "gammapilot", "spec"], stdout=write,
                              stderr=subprocess.PIPE, text=True, timeout=120,
                              env={**os.environ, "PYTHONPATH": str(ROOT)})
    finally:
        os.close(write)
    assert (proc.returncode, proc.stderr) == (141, "")


def test_scene_show_writes_its_png_and_under_its_cache_dir_only_and_says_nothing_on_stderr(
        tmp_path):
    """pybullet's "build time" line is not printed; the robot's meshes go under --cache-dir
    too, not into the working folder."""
    proc = subprocess.run([sys.executable, "-m", "gammapilot", "scene", "show", "--width", "32",
                           "--height", "32", "--cache-dir", "cache", "--out", "s.png"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "s.png"]
    assert (tmp_path / "cache" / "robot").is_dir()


# the fixture's files as the matrix shows them
SHOWN_AS = {"tmp": "TMP", "onnx": "policy.onnx", "folder": "folder/", "junk_onnx": "junk.onnx",
            "png_stl": "png.stl", "junk_stl": "junk.stl", "txt": "notes.txt",
            "corrupt_h5": "corrupt.h5", "h5": "demos.h5", "other_h5": "other.h5", "run": "run/",
            "shard0": "shard0.h5", "shard2": "shard2.h5",
            "counts_v2": "counts-v2.safetensors", "counts_alone": "counts-alone.safetensors",
            "counts_negative": "counts-negative.safetensors"}


def matrix(results: dict[str, tuple[Path, subprocess.CompletedProcess]], tmp: str) -> str:
    """The bad-input matrix as a markdown table: command, input, the line printed, exit
    code (the fixture's folder shown as TMP)."""
    rows = ["| command | input | what it printed | exit |", "|---|---|---|---|"]
    for name, argv, _, _ in CASES:
        _, proc = results[name]
        words = argv.split()
        n = 2 if words[0] in ("scene", "wire") or words[1:2] == ["merge"] else 1
        line = " ".join(proc.stderr.split()).replace(tmp, "TMP").replace("|", "\\|")
        line = re.sub(r"-\d{8}-\d{6}\b", "-YYYYMMDD-HHMMSS", line)  # a run named by the clock
        shown = " ".join(words[n:]).format(**SHOWN_AS).replace("|", "\\|")
        rows.append(f"| `{' '.join(words[:n])}` | `{shown}` | {line} | {proc.returncode} |")
    return "\n".join(rows)


def test_the_matrix_has_a_row_per_case_with_its_exit_code(results, tmp_path_factory):
    """The figure of docs/errors.md: `python -m tests.test_bad_input` prints it."""
    table = matrix(results, str(tmp_path_factory.getbasetemp()))
    rows = table.splitlines()[2:]
    assert len(rows) == len(CASES) >= 60
    assert all(row.endswith((" | 1 |", " | 2 |")) for row in rows), table
    print(f"\n{table}")  # shown with -s


# docs/errors.md holds the matrix between these lines (`--write` puts it there)
DOC = ROOT / "docs" / "errors.md"
BEGIN = "<!-- the matrix: .venv/bin/python -m tests.test_bad_input --write -->"
END = "<!-- end of the matrix -->"


# and says how many cases the matrix holds in these words (`--write` puts the number in)
COUNT = re.compile(r"drives (\d+) cases")


def with_count(text: str) -> str:
    """docs/errors.md's text saying len(CASES) where it says how many cases there are."""
    if not COUNT.search(text):
        raise ValueError(f"{DOC}: no {COUNT.pattern!r} to hold the number of cases")
    return COUNT.sub(f"drives {len(CASES)} cases", text, count=1)


def documented_matrix(text: str) -> str:
    """The matrix docs/errors.md shows (between BEGIN and END)."""
    if BEGIN not in text or END not in text:
        raise ValueError(f"{DOC}: no matrix between {BEGIN!r} and {END!r}")
    return text[text.index(BEGIN) + len(BEGIN) : text.index(END)].strip()


def test_docs_errors_md_shows_what_the_commands_print(results):
    """docs/errors.md's matrix is this run's, line for line: a changed message shows here."""
    tmp = next(iter(results.values()))[0].parent.parent  # the cases run in TMP/cwd/<name>
    text = DOC.read_text()
    assert documented_matrix(text) == matrix(results, str(tmp)) and with_count(text) == text, (
        "docs/errors.md's matrix is out of date: run .venv/bin/python -m tests.test_bad_input "
        "--write")


if __name__ == "__main__":  # the matrix, printed or (--write) put into docs/errors.md
    import tempfile

    from gammapilot.common.atomic import atomic_write_text

    with tempfile.TemporaryDirectory() as d:
        table = matrix(run_cases(Path(d)), d)
    if sys.argv[1:] == ["--write"]:
        text = DOC.read_text()
        documented_matrix(text)  # the markers must be there
        head, tail = text.split(BEGIN, 1)[0], text.split(END, 1)[1]
        atomic_write_text(DOC, with_count(f"{head}{BEGIN}\n\n{table}\n\n{END}{tail}"))
        print(f"wrote the matrix ({len(CASES)} cases) into {DOC}")
    elif sys.argv[1:]:
        raise SystemExit("usage: python -m tests.test_bad_input [--write]")
    else:
        print(table)
