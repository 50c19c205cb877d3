# Results tables of README.md and docs/*.md: one spec per table, rendered by
# `make docs` (python -m visuomotor_ros.docs) between the markers
#   <!-- BEGIN GENERATED: table NAME --> ... <!-- END GENERATED: table NAME -->
# and checked by test/test_docs.py. A missing file or key fails with its name.
#
# A spec:
#   source:      the default JSON (relative to the repository root)
#   command:     the command that writes it (printed under the table)
#   row_header:  header of the label column (omit it for no label column)
#   columns:     [{header, <cell spec>}]        one per column
#   rows:        [{label, key, <cell spec>, cells: {header: <cell spec>}}]
#                `{key}` in a column's path is replaced by the row's key; cell-spec
#                keys on a row apply to all its cells; `cells` overrides one column.
#   note:        text after the source line
# A cell spec:
#   path: a.b.c | paths: [a.b, a.c]  JSON keys, dot-separated (a list for keys with dots;
#                                    list elements by index: a.0)
#   template: '{0} ({1}–{2})'        combines the formatted values (default: ' / ')
#   format: '{:.2f}'                 Python format of each number (default '{:.3g}')
#   formats: ['{:.0f}', '{:.2f}']    one format per path of `paths`
#   scale: 1e-6                      multiplies numbers before formatting
#   if_null: never                   text of a JSON null (without it, null is an error)
#   at_most / at_least: 5.0 | path   the cell is the check yes/no instead of the value
#   if_true / if_false               texts of booleans (default yes / **no**)
#   thousands: true                  thin-space thousands separators (with '{:,.0f}')
#   join: ' / '                      separator of list elements (default ', ')
#   text: '~500'                     a literal (never a measurement)
#   source: results/other.json       this cell's JSON
#
# To add a row: append {label: ..., key: ...} to `rows`; e.g. for the arms of
# results/convergence.json `summary.<arm>.settle_updates.median`, key: <arm>.

headline:
  command: make experiments; make bench
  row_header: figure
  columns:
    - {header: paper, text: ''}
    - {header: ours, text: ''}
    - {header: goal, text: ''}
    - {header: 'met?', text: ''}
  rows:
    - label: 'Fig. 4: updates until the initial tile settles (median of 3 seeds)'
      source: results/convergence.json
      cells:
        paper: {path: paper_settle_updates, format: '~{:.0f}'}
        ours: {path: summary.improved.settle_updates.median, format: '{:,.0f}', thousands: true,
               if_null: never}
        goal: {path: goal_settle_updates, format: '≤ {:.0f}'}
        'met?': {path: goal_met}
    - label: 'Fig. 6: updates to re-settle after a grasp change (best arm)'
      source: results/adaptation.json
      cells:
        paper: {path: paper_resettle_updates, format: '~{:.0f}'}
        ours: {paths: ['summary.detection, excited x1e4.settle_updates.median',
                       'summary.detection, excited x1e4.error_at_1000_px.median'],
               formats: ['{:.0f}', '{:.2f}'], if_null: not within the run,
               template: '{0} ({1} px left at +1 000)'}
        goal: {path: goal_resettle_updates, format: '≤ {:.0f}'}
        'met?': {path: goal_met}
    - label: 'Table I: image-space MAE Lx, Ly, Rx, Ry (px; 4 targets)'
      source: results/image_error.json
      cells:
        paper: {path: paper_table_I_px, format: '{:.3f}'}
        ours: {path: summary.ours.all.table_I_all_targets_px.median, format: '{:.3f}'}
        goal: {path: goal_px, format: '≤ {:.2f} each'}
        'met?': {path: goal_met_all}
    - label: 'Fig. 7: translation MAE x, y, z of the estimated transform (mm)'
      source: results/euclidean_error.json
      cells:
        paper: {text: plot only}
        ours: {path: summary.ours.all.translation_mae_mm.median, format: '{:.1f}'}
        goal: {text: '—'}
        'met?': {text: '—'}
    - label: 'servo benchmark, 100 starts ≤ 10 cm / 15°: success'
      source: results/servo_benchmark.json
      cells:
        paper: {text: 'single step, no rate'}
        ours: {paths: [summary.ours.success_rate, summary.ibvs.success_rate,
                       summary.broyden.success_rate],
               format: '{:.0%}', template: '{0} (IBVS {1}, Broyden {2})'}
        goal: {path: goals.success_rate, format: '≥ {:.0%}'}
        'met?': {path: goals_met.success_rate}
    - label: 'servo benchmark: iterations, median / p90'
      source: results/servo_benchmark.json
      cells:
        paper: {path: paper.iterations, format: '{:.0f} (single step)'}
        ours: {paths: [summary.ours.iterations_median, summary.ours.iterations_p90],
               format: '{:.0f}'}
        goal: {path: goals.iterations_median, format: 'median ≤ {:.0f}'}
        'met?': {path: goals_met.iterations_median}
    - label: 'one of five targets jumps 20 px: success (Cauchy / Huber / least squares)'
      source: results/servo_benchmark.json
      cells:
        paper: {text: '—'}
        ours: {paths: [summary.jump_cauchy.success_rate, summary.jump_huber.success_rate,
                       summary.jump_linear.success_rate], format: '{:.0%}'}
        goal: {text: '—'}
        'met?': {text: '—'}
    - label: 'rank-1 update, learner hot path (µs)'
      source: results/bench_core.json
      cells:
        paper: {path: paper_us_per_update, format: '{:.0f}'}
        ours: {path: hot_path.us_per_update, format: '{:.2f}'}
        goal: {text: '≤ 1'}
        'met?': {path: hot_path.us_per_update, at_most: 1.0}
    - label: 'rank-1 updates per 30 Hz frame, no frame over 33 ms'
      source: results/bench_core.json
      cells:
        paper: {path: paper_updates_per_frame, format: '~{:,.0f}', thousands: true}
        ours: {path: updates_per_30hz_frame_sustained, format: '{:,.0f}', thousands: true}
        goal: {path: goal_updates_per_frame, format: '≥ {:,.0f}', thousands: true}
        'met?': {path: updates_per_30hz_frame_sustained, at_least: goal_updates_per_frame}
    - label: 'features → servo goal over DDS, median (ms)'
      source: results/bench_latency.json
      cells:
        paper: {text: '—'}
        ours: {path: features_to_goal_ms.median, format: '{:.1f}'}
        goal: {path: goal_ms, format: '≤ {:.0f}'}
        'met?': {path: goal_met}

convergence:
  source: results/convergence.json
  command: .venv/bin/python -m visuomotor_ros.experiments.convergence
  row_header: pairing (LearnerConfig)
  columns:
    - header: rows consumed before the bootstrap, median (min–max)
      paths: ['summary.{key}.bootstrap_updates.median', 'summary.{key}.bootstrap_updates.min',
              'summary.{key}.bootstrap_updates.max']
      format: '{:,.0f}'
      thousands: true
      template: '{0} ({1}–{2})'
    - header: updates until settled, median (min–max)
      paths: ['summary.{key}.settle_updates.median', 'summary.{key}.settle_updates.min',
              'summary.{key}.settle_updates.max']
      format: '{:,.0f}'
      thousands: true
      if_null: never
      template: '{0} ({1}–{2})'
    - header: seeds never settled
      path: 'summary.{key}.settle_updates.not_settled'
      format: '{:d}'
    - header: frames until settled, median
      path: 'summary.{key}.settle_frame.median'
      format: '{:,.0f}'
      thousands: true
      if_null: never
    - header: final held-out error, median (min–max) px
      paths: ['summary.{key}.final_error_px.median', 'summary.{key}.final_error_px.min',
              'summary.{key}.final_error_px.max']
      format: '{:.2f}'
      template: '{0} ({1}–{2})'
  rows:
    - {label: "`all` (the core's default)", key: baseline}
    - {label: '`novel`', key: novel pairs}
    - {label: '`novel`, `min_excitation` 0.3', key: improved}

adaptation:
  source: results/adaptation.json
  command: .venv/bin/python -m visuomotor_ros.experiments.adaptation
  row_header: arm
  columns:
    - header: '+150 updates (px)'
      paths: ['summary.{key}.error_at_150_px.median', 'summary.{key}.error_at_150_px.min',
              'summary.{key}.error_at_150_px.max']
      format: '{:.2f}'
      template: '{0} ({1}–{2})'
    - header: '+500'
      paths: ['summary.{key}.error_at_500_px.median', 'summary.{key}.error_at_500_px.min',
              'summary.{key}.error_at_500_px.max']
      format: '{:.2f}'
      template: '{0} ({1}–{2})'
    - header: '+1 000'
      paths: ['summary.{key}.error_at_1000_px.median', 'summary.{key}.error_at_1000_px.min',
              'summary.{key}.error_at_1000_px.max']
      format: '{:.2f}'
      template: '{0} ({1}–{2})'
    - header: peak after the change
      path: 'summary.{key}.peak_error_after_change_px.median'
      format: '{:.2f}'
    - header: updates until re-settled, median
      path: 'summary.{key}.settle_updates.median'
      format: '{:.0f}'
      if_null: not within the run
  rows:
    - {label: "no adaptation (the paper's RLS)", key: no adaptation}
    - {label: 'forgetting λ = 0.995, no wind-up guard', key: forgetting}
    - {label: 'change detection, Σ × 1e4', key: detection x1e4}
    - {label: 'change detection, Σ × 100', key: detection}
    - {label: 'change detection, reset in the excited subspace × 1e4',
       key: 'detection, excited x1e4'}

image_error:
  source: results/image_error.json
  command: .venv/bin/python -m visuomotor_ros.experiments.accuracy
  row_header: estimator
  columns:
    - header: Table I, 4 targets (px)
      path: 'summary.{key}.all.table_I_all_targets_px.median'
      format: '{:.3f}'
    - header: Table I, target 0 (px)
      path: 'summary.{key}.all.table_I_target0_px.median'
      format: '{:.3f}'
    - header: Table I, second half of the frames (px)
      path: 'summary.{key}.settled.table_I_all_targets_px.median'
      format: '{:.3f}'
    - header: prediction of the true motion (px)
      path: 'summary.{key}.all.fk_prediction_mae_px.median'
      format: '{:.3f}'
  rows:
    - {label: 'ours (extended RLS, precision-weighted average)', key: ours}
    - {label: 'extended RLS, plain mean (Eq. 18)', key: mean}
    - {label: "the paper's algebraic RLS, plain mean", key: paper}
    - {label: 'exact parameters, tracked states (the tracking floor)', key: oracle}
    - {label: 'exact parameters, noise-free states (checks the protocol)', key: truth,
       format: '{:.1e}'}
  note: >-
    Median over seeds of the mean absolute error per coordinate (Lx, Ly, Rx, Ry). The
    paper's Table I (one target): see the headline table.

table_I_spread:
  source: results/image_error.json
  command: .venv/bin/python -m visuomotor_ros.experiments.accuracy
  row_header: coordinate
  columns:
    - header: median (px)
      path: 'summary.ours.all.table_I_all_targets_px.median.{key}'
      format: '{:.3f}'
    - header: min over seeds
      path: 'summary.ours.all.table_I_all_targets_px.min.{key}'
      format: '{:.3f}'
    - header: max over seeds
      path: 'summary.ours.all.table_I_all_targets_px.max.{key}'
      format: '{:.3f}'
    - header: paper (one target)
      path: 'paper_table_I_px.{key}'
      format: '{:.4f}'
  rows:
    - {label: Lx, key: 0}
    - {label: Ly, key: 1}
    - {label: Rx, key: 2}
    - {label: Ry, key: 3}

euclidean_error:
  source: results/euclidean_error.json
  command: .venv/bin/python -m visuomotor_ros.experiments.accuracy
  row_header: estimator
  columns:
    - header: translation MAE x, y, z (mm)
      path: 'summary.{key}.all.translation_mae_mm.median'
      format: '{:.2f}'
    - header: orientation MAE (°)
      path: 'summary.{key}.all.orientation_mae_deg.median'
      format: '{:.2f}'
    - header: translation error / motion, median
      path: 'summary.{key}.all.translation_error_over_motion_median.median'
      format: '{:.3f}'
  rows:
    - {label: ours, key: ours}
    - {label: 'extended RLS, plain mean', key: mean}
    - {label: "the paper's algebraic RLS", key: paper}
    - {label: 'exact parameters, tracked states', key: oracle}

tracking_floor:
  source: results/image_error.json
  command: .venv/bin/python -m visuomotor_ros.experiments.accuracy
  row_header: seed
  columns:
    - header: tracked − true, mean absolute Lx, Ly, Rx, Ry (px)
      path: 'tracking_error_per_seed.{key}.mae_px'
      format: '{:.3f}'
    - header: largest (px)
      path: 'tracking_error_per_seed.{key}.max_px'
      format: '{:.2f}'
  rows:
    - {label: '0', key: '0'}
    - {label: '1', key: '1'}
    - {label: '2', key: '2'}

servo_benchmark:
  source: results/servo_benchmark.json
  command: .venv/bin/python -m visuomotor_ros.experiments.servo_benchmark
  row_header: method
  columns:
    - {header: success, path: 'summary.{key}.success_rate', format: '{:.0%}'}
    - header: iterations median / p90
      paths: ['summary.{key}.iterations_median', 'summary.{key}.iterations_p90']
      format: '{:.0f}'
    - header: final pose error, median (p90)
      paths: ['summary.{key}.translation_mm_median', 'summary.{key}.rotation_deg_median',
              'summary.{key}.translation_mm_p90', 'summary.{key}.rotation_deg_p90']
      format: '{:.2f}'
      template: '{0} mm / {1}° ({2} mm / {3}°)'
    - header: final image error, median (px)
      path: 'summary.{key}.final_error_px_median'
      format: '{:.2f}'
  rows:
    - {label: 'ours (learned, uncalibrated; Cauchy)', key: ours}
    - {label: 'IBVS (calibrated)', key: ibvs}
    - {label: 'Broyden (uncalibrated)', key: broyden}
    - {label: "ours, the paper's single step", key: single_step}
  note: >-
    Iterations and errors are over the successful runs of each method (100 starts).

servo_robust:
  source: results/servo_benchmark.json
  command: .venv/bin/python -m visuomotor_ros.experiments.servo_benchmark
  row_header: one of five targets mis-tracked, loss
  columns:
    - {header: success, path: 'summary.{key}.success_rate', format: '{:.0%}'}
    - header: iterations median / p90
      paths: ['summary.{key}.iterations_median', 'summary.{key}.iterations_p90']
      format: '{:.0f}'
      if_null: '—'
    - header: final image error of the good targets, median (px)
      path: 'summary.{key}.final_error_px_median'
      format: '{:.2f}'
      if_null: '—'
  rows:
    - {label: 'wrong id, least squares', key: wrong_id_linear}
    - {label: 'wrong id, Huber', key: wrong_id_huber}
    - {label: 'wrong id, Cauchy', key: wrong_id_cauchy}
    - {label: '20 px jump, least squares', key: jump_linear}
    - {label: '20 px jump, Huber', key: jump_huber}
    - {label: '20 px jump, Cauchy', key: jump_cauchy}

bench_core:
  source: results/bench_core.json
  command: .venv/bin/python scripts/bench_core.py
  row_header: figure
  columns:
    - {header: measured, text: ''}
  rows:
    - {label: 'rank-1 update, RLS kernel, blocks of rows (µs)',
       path: kernel_block_us_per_update, format: '{:.2f}'}
    - {label: 'rank-1 update, RLS kernel, single-row calls (µs)',
       path: kernel_rank1_us_per_update, format: '{:.2f}'}
    - {label: 'rank-1 update, whole `observe()` hot path (µs)',
       path: hot_path.us_per_update, format: '{:.2f}'}
    - {label: 'speed-up over the paper (hot path / kernel)',
       paths: [speed_up_vs_paper_hot_path, speed_up_vs_paper_kernel], format: '{:.1f}×'}
    - {label: 'rank-1 updates per 30 Hz frame at the hot path cost',
       path: updates_per_30hz_frame_hot_path, format: '{:,.0f}', thousands: true}
    - {label: 'rank-1 updates per 30 Hz frame, no frame over 33 ms (budget sweep)',
       path: updates_per_30hz_frame_sustained, format: '{:,.0f}', thousands: true}
    - {label: 'hot path: seconds per frame, mean / p90',
       paths: [hot_path.seconds_per_frame_mean, hot_path.seconds_per_frame_p90],
       format: '{:.3f}'}
    - {label: '`confidence()` with its parameters, per target (ms)',
       path: hot_path.confidence_ms_per_target, format: '{:.2f}'}
    - {label: 'tiles held after the first 100 000 updates',
       path: memory_after_100k_updates.tiles_held, format: '{:,.0f}', thousands: true}
    - {label: 'their store / resident growth (MB)',
       paths: [memory_after_100k_updates.tile_store_bytes,
               memory_after_100k_updates.resident_growth_bytes],
       scale: 1.0e-6, format: '{:.0f}'}
    - {label: 'BLAS threads', path: threads, format: '{:d}'}

budget_sweep:
  source: results/bench_core.json
  command: .venv/bin/python scripts/bench_core.py
  columns:
    - {header: budget (updates per frame), path: 'budget_sweep.{key}.budget', format: '{:,}',
       thousands: true}
    - {header: updates made per frame, path: 'budget_sweep.{key}.updates_per_frame',
       format: '{:,.0f}', thousands: true}
    - {header: mean frame (ms), path: 'budget_sweep.{key}.seconds_per_frame_mean',
       scale: 1000, format: '{:.1f}'}
    - {header: longest frame (ms), path: 'budget_sweep.{key}.seconds_per_frame_max',
       scale: 1000, format: '{:.1f}'}
    - {header: frames over 33.3 ms, path: 'budget_sweep.{key}.frames_over_period',
       format: '{:d}'}
  rows:
    - {key: 0}
    - {key: 1}
    - {key: 2}
    - {key: 3}
    - {key: 4}

bench_latency:
  source: results/bench_latency.json
  command: .venv/bin/python scripts/bench_latency.py
  row_header: span (ms)
  columns:
    - {header: median, path: '{key}.median', format: '{:.1f}'}
    - {header: p90, path: '{key}.p90', format: '{:.1f}'}
  rows:
    - {label: 'features → goal (end to end)', key: features_to_goal_ms}
    - {label: 'of which features → parameters (learner)', key: features_to_parameters_ms}

soak_run:
  source: results/soak.json
  command: make soak
  row_header: figure
  columns:
    - {header: value, text: ''}
  rows:
    - {label: 'stereo frames run / completed', paths: [frames_run, completed], format: '{:,}',
       thousands: true}
    - {label: 'wall / simulated seconds', paths: [wall_seconds, simulated_seconds],
       format: '{:.0f}'}
    - {label: 'rank-1 updates / frames learned / frames dropped by the learner',
       paths: [learner_final.rank1_updates, learner_final.frames_learned,
               learner_final.frames_dropped], format: '{:,.0f}', thousands: true}
    - {label: 'learner updates per wall second, median (first / second half)',
       paths: [rates.updates_per_s.first_half.median, rates.updates_per_s.second_half.median],
       format: '{:,.0f}', thousands: true}
    - {label: 'bridge frames per wall second, median (first / second half)',
       paths: [rates.bridge_frames_per_s.first_half.median,
               rates.bridge_frames_per_s.second_half.median], format: '{:.0f}'}
    - {label: 'tiles: capacity / most held / evicted (lower bound)',
       paths: [tiles.capacity, tiles.max_held, tiles.evicted_from_checkpoints_lower_bound],
       format: '{:,.0f}', thousands: true}
    - {label: 'tiles bootstrapped at the end, left / right',
       paths: [learner_final.tiles_bootstrapped_left, learner_final.tiles_bootstrapped_right],
       format: '{:.0f}'}
    - {label: 'exit codes bridge / tracker / learner / servo',
       paths: [exit_codes.bridge, exit_codes.tracker, exit_codes.learner, exit_codes.servo],
       format: '{}'}

soak_memory:
  source: results/soak.json
  command: make soak
  row_header: node (MB)
  columns:
    - {header: RSS at start, path: 'memory.{key}.first_rss_mb', format: '{:.1f}'}
    - {header: peak, path: 'memory.{key}.peak_rss_mb', format: '{:.1f}'}
    - {header: final, path: 'memory.{key}.final_rss_mb', format: '{:.1f}'}
    - {header: 'slope, second half (per 10 000 frames)',
       path: 'memory.{key}.second_half_slope_mb_per_10k_frames', format: '{:+.2f}'}
    - {header: 'growth, second half', path: 'memory.{key}.second_half_growth_mb',
       format: '{:+.2f}'}
  rows:
    - {label: bridge, key: bridge}
    - {label: tracker, key: tracker}
    - {label: learner, key: learner}
    - {label: servo, key: servo}

demo:
  source: results/demo.json
  command: make demo
  row_header: figure
  columns:
    - {header: value, text: ''}
  rows:
    - {label: 'exploration until the rig model is observable (s of simulated time)',
       path: explore_seconds_sim, format: '{:.1f}'}
    - {label: 'rig model: frames, reprojection RMS (px)',
       paths: [rig_frames, rig_reprojection_rms_px], format: '{}'}
    - {label: 'live prediction error Lx, Ly, Rx, Ry (px)',
       path: live_prediction_error_lx_ly_rx_ry_px, format: '{:.3f}'}
    - {label: 'displacement from the goal (mm, °)', path: displacement_mm_deg,
       format: '{:.1f}'}
    - {label: 'servo image error per iteration (px)', path: servo_image_errors_px,
       format: '{:.3g}', join: ' → '}
    - {label: 'converged / iterations / tolerance (px)',
       paths: [servo_converged, servo_iterations, servo_tolerance_px], format: '{}'}
    - {label: 'final pose error (mm, °)', path: final_pose_error_mm_deg, format: '{:.2f}'}
    - {label: 'live grasp change: change alarms, re-exploration (s of simulated time)',
       paths: [grasp_change_alarms, reexplore_seconds_sim], format: '{}'}
    - {label: 'after the grasp change: image error per iteration (px)',
       path: after_grasp_change.servo_image_errors_px, format: '{:.3g}', join: ' → '}
    - {label: 'after the grasp change: converged / iterations',
       paths: [after_grasp_change.servo_converged, after_grasp_change.servo_iterations],
       format: '{}'}
    - {label: 'after the grasp change: final pose error (mm, °)',
       path: after_grasp_change.final_pose_error_mm_deg, format: '{:.2f}'}
    - {label: 'exit codes', path: exit_codes, format: '{}'}

# Waiting for results/prediction.json (the rig-model and hybrid learners); add it with
# a marker `<!-- BEGIN GENERATED: table prediction -->` in docs/experiments.md:
# prediction:
#   source: results/prediction.json
#   command: .venv/bin/python -m visuomotor_ros.experiments.prediction
#   row_header: learner
#   columns:
#     - {header: pinhole, path: 'summary.{key}.pinhole.frames_300.mae_px.median', format: '{:.2f}'}
#     - {header: model family, path: 'summary.{key}.model_family.frames_300.mae_px.median',
#        format: '{:.2f}'}
#     - {header: unmodelled, path: 'summary.{key}.unmodeled.frames_300.mae_px.median',
#        format: '{:.2f}'}
#   rows:
#     - {label: "the paper's tiles", key: paper}
#     - {label: tiles, key: tiles}
#     - {label: rig model, key: rig}
#     - {label: hybrid, key: hybrid}
