# The paper's experimental section (Sec. IV) as a grid for workflow/Snakefile:
#   Table I    ACT (recipe targets, and the paper's absolute ones), RCM-ACT w. Encoder,
#              RCM-ACT w/o Resample, RCM-ACT
#   Table II   1, 2, 3 fiducials for the realignment of training data and deployment
#   Table III  the action buffer (m, N)
#   Fig. 6     the chunk sweep, 30 .. 150 (offline metrics)
#   and beyond the paper: a fully relative action frame (Table I); drift with and without
#   online re-calibration (`drift`, the paper's Sec. IV-B mis-reaches and its future work); the
#   safety filter off and on (`safety`, the paper's Sec. V future work); on the paper rig, what its
#   calibration touches and drift cost the deployed run (`rig-costs`).
# Every Table I row is trained at three seeds and deployed on three scene sets of 20 trials,
# under both runtimes: the paper's (m = 0.8, N = 3, exponential weights, continuous gripper)
# and rcmact's (binary gripper with early close and armed release, ACT weights over N = 15).
# Every cell is cached as files, so the grid can be run a part at a time: `--config only=table1`
# runs Table I alone, and later sittings add the rest (docs/reproduce.md).
rig: paper                   # the simulator's rig profile (simulate --rig paper|ideal), in every record
threads: 1                   # torch threads of one training (two trainings share 2 cores)
workers: 2                   # simulator processes of `simulate demos` and each rollout
demos:                       # 30 scripted-expert demonstrations (DART noise 0.3 mm, the default)
  episodes: 30
  seed: 0
sync_args: []
folds: 5                     # trained on each of the five splits; the lowest held-out grasp
split_seed: 0                # deviation is deployed (paper Sec. IV-A, `rcmact select`)
trials: 20
seeds: [0, 1, 2]             # training seeds
scene_sets: [1000, 2000, 3000]   # rollout --seed: three sets of 20 scenes
# Training: the recipe, `rcmact train`'s default (docs/policy.md); a training adds its own
# options (`args`) or a TOML file (`config`, relative to workflow/config/).
rollout_args: []

episodes:                    # named episode sets: how they were synced, how many fiducials realign them
  synced: {sync: resample}                    # ACT: synced, not calibrated (robot frame)
  calibrated: {sync: resample, fiducials: 3}
  calibrated-index: {sync: index, fiducials: 3}   # sync --no-resample
  calibrated-f1: {sync: resample, fiducials: 1}
  calibrated-f2: {sync: resample, fiducials: 2}

trainings:                   # name -> episode set, and options (`args`) or a TOML file (`config`)
  act: {episodes: synced}
  act-absolute: {episodes: synced, config: train/absolute.toml}
  act-relative-frame: {episodes: synced, config: train/relative-frame.toml}
  rcm-act: {episodes: calibrated}
  rcm-act-index: {episodes: calibrated-index}
  rcm-act-f1: {episodes: calibrated-f1}
  rcm-act-f2: {episodes: calibrated-f2}
  rcm-act-chunk30: {episodes: calibrated, args: [--chunk, "30"]}
  rcm-act-chunk60: {episodes: calibrated, args: [--chunk, "60"]}
  rcm-act-chunk120: {episodes: calibrated, args: [--chunk, "120"]}
  rcm-act-chunk150: {episodes: calibrated, args: [--chunk, "150"]}

replays:                     # offline replay settings of `rcmact evaluate` (the buffer as deployed)
  paper: []                  # m = 0.8, N = 3, exponential weights, 5 Hz queries
  m0.6-n3: [--buffer-m, "0.6", --buffer-n, "3"]
  m0.9-n3: [--buffer-m, "0.9", --buffer-n, "3"]
  m0.8-n5: [--buffer-m, "0.8", --buffer-n, "5"]
  encoder: {config: replay/encoder.toml}    # the paper's buffer, z ~ N(0, I) at every query

runtimes:                    # deployment settings of `rcmact simulate rollout`: a preset or a file
  paper: {args: [--runtime, paper]}     # m = 0.8, N = 3, exponential weights, continuous gripper
  rcmact: {args: [--runtime, rcmact, --safety, "off"]}   # binary gripper (early close, armed release), ACT weights,
                          # N = 15; without the preset's safety filter, as the paper deploys (`safety` measures it)
  m0.6-n3: {config: runtime/m0.6-n3.toml}
  m0.9-n3: {config: runtime/m0.9-n3.toml}
  m0.8-n5: {config: runtime/m0.8-n5.toml}
  paper-encoder: {config: runtime/paper-encoder.toml}     # paper, z ~ N(0, I) at every query
  rcmact-encoder: {config: runtime/rcmact-encoder.toml}   # rcmact, z ~ N(0, I) at every query
  rcmact-online: {config: runtime/rcmact-online.toml}     # rcmact with online re-calibration (beyond the paper)
  rcmact-nodrift: {config: runtime/rcmact-nodrift.toml}   # rcmact, the robot/eye transform still
  rcmact-drift: {config: runtime/rcmact-drift.toml}       # rcmact, mid-episode drift, the start fit kept
  rcmact-online-drift: {config: runtime/rcmact-online-drift.toml}   # drift, online re-calibration
  rcmact-safety: {config: runtime/rcmact-safety.toml}     # rcmact as its preset deploys: every target filtered
  rcmact-exact-touches: {args: [--runtime, rcmact, --safety, "off"], rig: rig/exact-touches.toml}   # rcmact, the
                          # paper rig's calibration touches on the dimples' centres (a rig file over the paper rig)
  rcmact-exact-nodrift: {config: runtime/rcmact-nodrift.toml, rig: rig/exact-touches.toml}   # both, and no drift

experiments:
  table1:                    # Table I: grasp, reach, full task /20, completion, MSE, grasp deviation, latency
    rows:
      act: {label: ACT, training: act, runtimes: [paper, rcmact]}
      act-absolute: {label: "ACT, absolute targets (the paper's ACT)", training: act-absolute, runtimes: [paper, rcmact]}
      wo-resample: {label: RCM-ACT w/o Resample, training: rcm-act-index, runtimes: [paper, rcmact]}
      rcm-act: {label: RCM-ACT, training: rcm-act, runtimes: [paper, rcmact]}
      encoder:               # RCM-ACT's runs, the latent sampled at inference instead of z = 0
        label: RCM-ACT w. Encoder
        training: rcm-act
        replay: encoder
        runtimes: [paper-encoder, rcmact-encoder]
      relative-frame:        # on synced, uncalibrated episodes, next to ACT and RCM-ACT
        label: ACT, fully relative action frame
        training: act-relative-frame
        runtimes: [paper, rcmact]
  table2:                    # Table II: residuals (calibration), grasp deviation, success
    rows:
      f1: {label: 1 fiducial, training: rcm-act-f1, runtimes: [paper]}
      f2: {label: 2 fiducials, training: rcm-act-f2, runtimes: [paper]}
      f3: {label: 3 fiducials, training: rcm-act, runtimes: [paper]}
  table3:                    # Table III: the buffer (m, N): grasp deviation, latency (offline, same buffer), success
    rows:
      m0.6-n3: {label: "m = 0.6, N = 3", training: rcm-act, replay: m0.6-n3, runtimes: [m0.6-n3]}
      m0.8-n3: {label: "m = 0.8, N = 3", training: rcm-act, replay: paper, runtimes: [paper]}
      m0.9-n3: {label: "m = 0.9, N = 3", training: rcm-act, replay: m0.9-n3, runtimes: [m0.9-n3]}
      m0.8-n5: {label: "m = 0.8, N = 5", training: rcm-act, replay: m0.8-n5, runtimes: [m0.8-n5]}
  chunk:                     # Fig. 6: MSE, grasp deviation, latency against chunk (offline)
    rows:
      c30: {label: chunk 30, training: rcm-act-chunk30}
      c60: {label: chunk 60, training: rcm-act-chunk60}
      c90: {label: chunk 90, training: rcm-act}
      c120: {label: chunk 120, training: rcm-act-chunk120}
      c150: {label: chunk 150, training: rcm-act-chunk150}
  drift:                     # beyond the paper: RCM-ACT's deployed run, the transform still, drifting
    rows:                    # with the episode-start fit, and drifting with online re-calibration
      rcm-act:
        label: RCM-ACT
        training: rcm-act
        runtimes: [rcmact-nodrift, rcmact-drift, rcmact-online-drift]
  safety:                    # beyond the paper: RCM-ACT's deployed run with the safety filter off and on
    rows:                    # (retina contacts, least clearance, interventions, and what it costs)
      rcm-act:
        label: RCM-ACT
        training: rcm-act
        runtimes: [rcmact, rcmact-safety]
        scene_sets: [1000, 2000, 3000, 4000, 5000]   # 100 trials per runtime: contacts counted to 0/100
  rig-costs:                 # beyond the paper: what the paper rig's calibration touches and its drift cost
    rigs: [paper]            # RCM-ACT's deployed run: the same run on the same scenes, deployed with exact
    rows:                    # touches, without drift, and both (docs/results.md)
      rcm-act:
        label: RCM-ACT
        training: rcm-act
        runtimes: [rcmact, rcmact-exact-touches, rcmact-nodrift, rcmact-exact-nodrift]
