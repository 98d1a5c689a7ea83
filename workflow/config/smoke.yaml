# The reduced grid: every rule of workflow/Snakefile on 2 tiny simulated demonstrations, a
# couple of training steps and 2 trials per deployed cell, in a few minutes on 2 cores
# (tests/test_workflow.py). Its numbers mean nothing; that the grid runs end to end does.
rig: paper
threads: 1
workers: 1
demos:
  episodes: 2
  seed: 7
  args: [--image-size, 32x24, --camera-hz, "10"]
sync_args: [--rate, "10"]            # the 10 Hz cameras above
folds: 1                             # 2 demos cannot be split five ways: one run, its val episode held out
trials: 2
seeds: [0]
scene_sets: [1000]
train_config: smoke/train.toml       # a tiny model, two steps (relative to workflow/config/)
rollout_args: [--time-limit, "1"]

episodes:
  synced: {sync: resample}
  synced-index: {sync: index}
  calibrated: {sync: resample, fiducials: 3}
  calibrated-index: {sync: index, fiducials: 3}
  calibrated-f1: {sync: resample, fiducials: 1}

trainings:
  act: {episodes: synced}
  rcm-act: {episodes: calibrated}
  rcm-act-index: {episodes: calibrated-index}
  rcm-act-f1: {episodes: calibrated-f1}
  rcm-act-chunk4: {episodes: calibrated, args: [--chunk, "4"]}

replays:
  paper: []
  m0.6-n3: [--buffer-m, "0.6", --buffer-n, "3"]
  encoder: {config: replay/encoder.toml}

runtimes:
  paper: {args: [--runtime, paper]}
  rcmact: {args: [--runtime, rcmact]}
  m0.6-n3: {config: runtime/m0.6-n3.toml}
  paper-encoder: {config: runtime/paper-encoder.toml}

experiments:
  table1:
    rows:
      act: {label: ACT, training: act, runtimes: [paper]}
      wo-resample: {label: RCM-ACT w/o Resample, training: rcm-act-index, runtimes: [paper]}
      rcm-act: {label: RCM-ACT, training: rcm-act, runtimes: [paper, rcmact]}
      encoder: {label: RCM-ACT w. Encoder, training: rcm-act, replay: encoder, runtimes: [paper-encoder]}
  table2:
    rows:
      f1: {label: 1 fiducial, training: rcm-act-f1, runtimes: [paper]}
      f3: {label: 3 fiducials, training: rcm-act, runtimes: [paper]}
  table3:
    rows:
      m0.6-n3: {label: "m = 0.6, N = 3", training: rcm-act, replay: m0.6-n3, runtimes: [m0.6-n3]}
  chunk:
    rows:
      c4: {label: chunk 4, training: rcm-act-chunk4}
      c6: {label: chunk 6, training: rcm-act}
