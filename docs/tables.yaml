# Results tables of README.md and docs/*.md: one spec per table, rendered by
# `make docs` (python -m visuomotor_ros.docs) between the markers
#   <!-- BEGIN GENERATED: table NAME --> ... <!-- END GENERATED: table NAME -->
# and checked by test/test_docs.py. A missing file or key fails with its name (unless
# the cell gives `if_missing`: an arm not run in some world shows that text).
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
#   if_null: never                   text of a JSON null (without it, null is an error); a
#                                    cell of several paths that are all null shows it once
#   if_missing: '—'                  text of an absent key (an arm not run in a world);
#                                    without it, an absent key is an error
#   at_most / at_least: 5.0 | path   the cell is the check yes/no instead of the value
#   if_true / if_false               texts of booleans (default yes / **no**)
#   thousands: true                  thin-space thousands separators (with '{:,.0f}')
#   join: ' / '                      separator of list elements (default ', ')
#   text: '~500'                     a literal (never a measurement)
#   source: results/other.json       this cell's JSON
#
# To add a row: append {label: ..., key: ...} to `rows`; e.g. for the arms of
# results/convergence.json `summary.<arm>.settle_frames.median`, key: <arm>.

headline:
  command: make experiments; make bench
  row_header: figure
  columns:
    - {header: paper, text: ''}
    - {header: ours, text: ''}
    - {header: goal, text: ''}
    - {header: 'met?', text: ''}
  rows:
    - label: 'Fig. 4: frames until the prediction at s1 settles (hybrid, median over seeds)'
      source: results/convergence.json
      cells:
        paper: {text: '—'}
        ours: {paths: [summary.hybrid.settle_frames.median, config.seeds],
               formats: ['{:.0f}', '{:d}'], template: '{0} (seeds {1})', if_null: never}
        goal: {path: goals.settle_frames, format: '≤ {:.0f}'}
        'met?': {path: goals_met.hybrid.settle_frames.met}
    - label: 'Fig. 4: updates until it settles (hybrid)'
      source: results/convergence.json
      cells:
        paper: {path: paper_settle_updates, format: '~{:.0f}'}
        ours: {path: summary.hybrid.settle_updates.median, format: '{:,.0f}', thousands: true,
               if_null: never}
        goal: {path: goals.settle_updates, format: '≤ {:.0f}'}
        'met?': {path: goals_met.hybrid.settle_updates.met}
    - label: 'Fig. 6: frames to re-settle after a grasp change (hybrid)'
      source: results/adaptation.json
      cells:
        paper: {text: '—'}
        ours: {paths: [summary.hybrid.resettle_frames.median, config.seeds],
               formats: ['{:.0f}', '{:d}'], template: '{0} (seeds {1})',
               if_null: not within the run}
        goal: {path: goals.resettle_frames, format: '≤ {:.0f}'}
        'met?': {path: goals_met.hybrid.resettle_frames.met}
    - label: 'Fig. 6: updates to re-settle (hybrid)'
      source: results/adaptation.json
      cells:
        paper: {path: paper_resettle_updates, format: '~{:.0f}'}
        ours: {path: summary.hybrid.resettle_updates.median, format: '{:,.0f}', thousands: true,
               if_null: not within the run}
        goal: {path: goals.resettle_updates, format: '≤ {:.0f}'}
        'met?': {path: goals_met.hybrid.resettle_updates.met}
    - label: 'true-motion prediction after 300 frames, pinhole lens (hybrid, px)'
      source: results/prediction.json
      cells:
        paper: {text: '—'}
        ours: {paths: [summary.hybrid.pinhole.frames_300.mae_px.median, config.seeds],
               formats: ['{:.3f}', '{:d}'], template: '{0} (seeds {1})', if_null: no estimate}
        goal: {path: goals.mae_px, format: '≤ {:.2f}'}
        'met?': {path: goals_met.hybrid_pinhole.met}
    - label: "the same, distortion of the rig model's family (hybrid, px)"
      source: results/prediction.json
      cells:
        paper: {text: '—'}
        ours: {path: summary.hybrid.model_family.frames_300.mae_px.median, format: '{:.3f}',
               if_null: no estimate}
        goal: {path: goals.mae_px, format: '≤ {:.2f}'}
        'met?': {path: goals_met.hybrid_model_family.met}
    - label: 'the same, distortion the rig model cannot hold: hybrid vs rig model alone (px)'
      source: results/prediction.json
      cells:
        paper: {text: '—'}
        ours: {paths: [summary.hybrid.unmodeled.frames_300.mae_px.median,
                       summary.rig.unmodeled.frames_300.mae_px.median],
               format: '{:.3f}', template: '{0} (rig {1})', if_null: no estimate}
        goal: {path: goals.unmodeled_hybrid_over_rig, format: 'hybrid ≤ {:.1f} × rig'}
        'met?': {path: goals_met.hybrid_over_rig_unmodeled.met}
    - label: 'Table I: image-space MAE Lx, Ly, Rx, Ry (px; 4 targets; hybrid)'
      source: results/image_error.json
      cells:
        paper: {path: paper_table_I_px, format: '{:.3f}'}
        ours: {path: summary.hybrid.all.table_I_all_targets_px.median, format: '{:.3f}',
               if_null: no estimate, if_missing: no estimate}
        goal: {path: goal_px, format: '≤ {:.2f} each'}
        'met?': {path: goal_met_all}
    - label: 'Fig. 7: translation MAE x, y, z of the estimated transform (mm; hybrid)'
      source: results/euclidean_error.json
      cells:
        paper: {text: plot only}
        ours: {path: summary.hybrid.all.translation_mae_mm.median, format: '{:.1f}',
               if_null: no estimate, if_missing: no estimate}
        goal: {text: '—'}
        'met?': {text: '—'}
    - label: 'servo benchmark: success (hybrid)'
      source: results/servo_benchmark.json
      cells:
        paper: {text: 'single step, no rate'}
        ours: {paths: [summary.hybrid.success_rate, summary.ibvs.success_rate,
                       summary.broyden.success_rate, summary.hybrid.runs],
               formats: ['{:.0%}', '{:.0%}', '{:.0%}', '{:d}'],
               template: '{0} (IBVS {1}, Broyden {2}; {3} starts)'}
        goal: {path: goals.issue_10.success_rate, format: '{:.0%}'}
        'met?': {path: goals_met.hybrid_success_all}
    - label: 'servo benchmark: final pose error, median (hybrid vs calibrated IBVS)'
      source: results/servo_benchmark.json
      cells:
        paper: {text: '—'}
        ours: {paths: [summary.hybrid.translation_mm_median, summary.hybrid.rotation_deg_median,
                       summary.ibvs.translation_mm_median, summary.ibvs.rotation_deg_median],
               format: '{:.2f}', template: '{0} mm / {1}° (IBVS {2} mm / {3}°)',
               if_null: no successful run}
        goal: {path: goals.issue_10.translation_mm_median}
        'met?': {path: goals_met.hybrid_pose_error_vs_ibvs}
    - label: 'servo benchmark: iterations, median / p90 (hybrid)'
      source: results/servo_benchmark.json
      cells:
        paper: {path: paper.iterations, format: '{:.0f} (single step)'}
        ours: {paths: [summary.hybrid.iterations_median, summary.hybrid.iterations_p90],
               format: '{:.0f}', if_null: no successful run}
        goal: {path: goals.iterations_median, format: 'median ≤ {:.0f}'}
        'met?': {path: goals_met.iterations_median}
    - label: 'one of five targets jumps 20 px: success (Cauchy; Huber / least squares)'
      source: results/servo_benchmark.json
      cells:
        paper: {text: '—'}
        ours: {paths: [summary.jump_cauchy.success_rate, summary.jump_huber.success_rate,
                       summary.jump_linear.success_rate], format: '{:.0%}',
               template: '{0} ({1} / {2})'}
        goal: {path: goals.outliers_success_rate, format: 'Cauchy ≥ {:.0%}'}
        'met?': {path: goals_met.jump_cauchy}
    - label: 'one of five targets has a wrong id: success (Cauchy; Huber / least squares)'
      source: results/servo_benchmark.json
      cells:
        paper: {text: '—'}
        ours: {paths: [summary.wrong_id_cauchy.success_rate, summary.wrong_id_huber.success_rate,
                       summary.wrong_id_linear.success_rate], format: '{:.0%}',
               template: '{0} ({1} / {2})'}
        goal: {path: goals.outliers_success_rate, format: 'Cauchy ≥ {:.0%}'}
        'met?': {path: goals_met.wrong_id_cauchy}
    - label: 'rank-1 update, RLS kernel on blocks (µs)'
      source: results/bench_core.json
      cells:
        paper: {path: paper_us_per_update, format: '{:.0f}'}
        ours: {path: kernel_block_us_per_update, format: '{:.3f}'}
        goal: {text: '≤ 0.3'}
        'met?': {path: kernel_block_us_per_update, at_most: 0.3}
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
    - label: 'features → servo goal over DDS, median / p90 (ms)'
      source: results/bench_latency.json
      cells:
        paper: {text: '—'}
        ours: {paths: [features_to_goal_ms.median, features_to_goal_ms.p90], format: '{:.1f}',
               template: '{0} / {1}'}
        goal: {text: '≤ 5 / ≤ 10'}
        'met?': {path: goal_met}
    - label: 'the graph at 30 Hz, 640 × 480, real time: stereo pairs learned (10 min)'
      source: results/realtime.json
      cells:
        paper: {text: 'every frame'}
        ours: {path: real_time.learned_share, scale: 100.0, format: '{:.2f} %'}
        goal: {text: '≥ 95 %'}
        'met?': {path: real_time.learned_share, at_least: 0.95}
    - label: 'the same run: bridge frames per wall second, graph up (frames simulated time fell behind)'
      source: results/realtime.json
      cells:
        paper: {text: '30 Hz'}
        ours: {paths: [real_time.bridge_frames_per_wall_s_sampled, real_time.bridge_frames_behind],
               formats: ['{:.2f}', '{:.0f}'], template: '{0} ({1} behind)'}
        goal: {text: '≥ 30 (0 behind)'}
        'met?': {path: real_time.bridge_frames_behind, at_most: 0}

convergence:
  source: results/convergence.json
  command: .venv/bin/python -m visuomotor_ros.experiments.convergence
  row_header: learner arm
  columns:
    - header: frames until settled, median (min–max)
      paths: ['summary.{key}.settle_frames.median', 'summary.{key}.settle_frames.min',
              'summary.{key}.settle_frames.max']
      format: '{:,.0f}'
      thousands: true
      if_null: never
      template: '{0} ({1}–{2})'
    - header: updates until settled, median (min–max)
      paths: ['summary.{key}.settle_updates.median', 'summary.{key}.settle_updates.min',
              'summary.{key}.settle_updates.max']
      format: '{:,.0f}'
      thousands: true
      if_null: never
      template: '{0} ({1}–{2})'
    - header: seeds never settled
      path: 'summary.{key}.settle_frames.not_settled'
      format: '{:d}'
    - header: final held-out error, median (min–max) px
      paths: ['summary.{key}.final_error_px.median', 'summary.{key}.final_error_px.min',
              'summary.{key}.final_error_px.max']
      format: '{:.3f}'
      if_null: no estimate
      template: '{0} ({1}–{2})'
    - header: floor, median (px)
      path: 'summary.{key}.floor_px.median'
      format: '{:.3f}'
      if_null: '—'
    - header: above the floor, median (px)
      path: 'summary.{key}.above_floor_px.median'
      format: '{:+.3f}'
      if_null: no estimate
    - header: frames per run
      path: 'config.frames.{key}'
      format: '{:,}'
      thousands: true
    - {header: seeds, path: config.seeds, format: '{:d}'}
  rows:
    - {label: "`paper` (the paper's tiles and RLS)", key: paper}
    - {label: '`tiles` (extended RLS)', key: tiles}
    - {label: '`rig` (rig model alone)', key: rig}
    - {label: '`hybrid` (rig model + residual tiles; default)', key: hybrid}

adaptation:
  source: results/adaptation.json
  command: .venv/bin/python -m visuomotor_ros.experiments.adaptation
  row_header: learner arm
  columns:
    - header: frames until re-settled, median (min–max)
      paths: ['summary.{key}.resettle_frames.median', 'summary.{key}.resettle_frames.min',
              'summary.{key}.resettle_frames.max']
      format: '{:,.0f}'
      thousands: true
      if_null: not within the run
      template: '{0} ({1}–{2})'
    - header: updates until re-settled, median
      path: 'summary.{key}.resettle_updates.median'
      format: '{:,.0f}'
      thousands: true
      if_null: not within the run
    - header: error before the change (px)
      path: 'summary.{key}.before_final_error_px.median'
      format: '{:.3f}'
      if_null: no estimate
    - header: peak after the change (px)
      path: 'summary.{key}.peak_error_after_change_px.median'
      format: '{:.3f}'
      if_null: no estimate
    - header: '+10 / +30 / +100 frames (px)'
      paths: ['summary.{key}.error_at_10_frames_px.median',
              'summary.{key}.error_at_30_frames_px.median',
              'summary.{key}.error_at_100_frames_px.median']
      format: '{:.3f}'
      if_null: no estimate
    - header: change alarms, median
      path: 'summary.{key}.change_alarms.median'
      format: '{:.0f}'
      if_null: '—'
    - header: frames before / after
      paths: [config.frames_before, 'config.frames_after.{key}']
      format: '{:,}'
      thousands: true
    - {header: seeds, path: config.seeds, format: '{:d}'}
  rows:
    - {label: '`paper`', key: paper}
    - {label: '`tiles`', key: tiles}
    - {label: '`rig`', key: rig}
    - {label: '`hybrid` (default)', key: hybrid}

prediction:
  source: results/prediction.json
  command: .venv/bin/python -m visuomotor_ros.experiments.prediction
  row_header: lens world
  columns:
    - header: '`paper`'
      paths: ['summary.paper.{key}.frames_300.mae_px.median',
              'summary.paper.{key}.frames_300.coverage.median']
      formats: ['{:.3f}', '{:.0%}']
      template: '{0} ({1})'
      if_null: no estimate
      if_missing: '—'
    - header: '`tiles`'
      paths: ['summary.tiles.{key}.frames_300.mae_px.median',
              'summary.tiles.{key}.frames_300.coverage.median']
      formats: ['{:.3f}', '{:.0%}']
      template: '{0} ({1})'
      if_null: no estimate
      if_missing: '—'
    - header: '`rig`'
      paths: ['summary.rig.{key}.frames_300.mae_px.median',
              'summary.rig.{key}.frames_300.coverage.median']
      formats: ['{:.3f}', '{:.0%}']
      template: '{0} ({1})'
      if_null: no estimate
      if_missing: '—'
    - header: '`hybrid`'
      paths: ['summary.hybrid.{key}.frames_300.mae_px.median',
              'summary.hybrid.{key}.frames_300.coverage.median']
      formats: ['{:.3f}', '{:.0%}']
      template: '{0} ({1})'
      if_null: no estimate
      if_missing: '—'
    - {header: states, path: config.states, format: '{:d}'}
    - {header: seeds, path: config.seeds, format: '{:d}'}
  rows:
    - {label: pinhole, key: pinhole}
    - {label: "the rig model's distortion family", key: model_family}
    - {label: 'unmodelled distortion (k3, image warp)', key: unmodeled}
  note: >-
    After 300 frames: mean absolute error (px) of the predicted true motion at the held-out
    states, median over seeds, with the share of states the arm has a prediction for in
    brackets; '—': the arm was not run in that world.

prediction_frames:
  source: results/prediction.json
  command: .venv/bin/python -m visuomotor_ros.experiments.prediction
  row_header: 'lens world: `rig` / `hybrid` (px)'
  columns:
    - header: 50 frames
      paths: ['summary.rig.{key}.frames_50.mae_px.median',
              'summary.hybrid.{key}.frames_50.mae_px.median']
      format: '{:.3f}'
      if_null: no estimate
      if_missing: '—'
    - header: 100 frames
      paths: ['summary.rig.{key}.frames_100.mae_px.median',
              'summary.hybrid.{key}.frames_100.mae_px.median']
      format: '{:.3f}'
      if_null: no estimate
      if_missing: '—'
    - header: 300 frames
      paths: ['summary.rig.{key}.frames_300.mae_px.median',
              'summary.hybrid.{key}.frames_300.mae_px.median']
      format: '{:.3f}'
      if_null: no estimate
      if_missing: '—'
    - header: 1 000 frames
      paths: ['summary.rig.{key}.frames_1000.mae_px.median',
              'summary.hybrid.{key}.frames_1000.mae_px.median']
      format: '{:.3f}'
      if_null: no estimate
      if_missing: '—'
    - header: ms per frame
      paths: ['summary.rig.{key}.ms_per_frame.median', 'summary.hybrid.{key}.ms_per_frame.median']
      format: '{:.0f}'
      if_null: '—'
      if_missing: '—'
  rows:
    - {label: pinhole, key: pinhole}
    - {label: "the rig model's distortion family", key: model_family}
    - {label: 'unmodelled distortion', key: unmodeled}
  note: >-
    Mean absolute error of the predicted true motion, median over seeds; 'no estimate': no
    prediction yet; '—': that frame count was not run for the arm.

image_error:
  source: results/image_error.json
  command: .venv/bin/python -m visuomotor_ros.experiments.accuracy
  row_header: estimator
  columns:
    - header: frames with an estimate (per seed)
      path: 'summary.{key}.frames'
      format: '{:,}'
      thousands: true
    - header: Table I, 4 targets (px)
      path: 'summary.{key}.all.table_I_all_targets_px.median'
      format: '{:.3f}'
      if_missing: '—'
      if_null: '—'
    - header: Table I, target 0 (px)
      path: 'summary.{key}.all.table_I_target0_px.median'
      format: '{:.3f}'
      if_missing: '—'
      if_null: '—'
    - header: Table I, second half of the frames (px)
      path: 'summary.{key}.settled.table_I_all_targets_px.median'
      format: '{:.3f}'
      if_missing: '—'
      if_null: '—'
    - header: prediction of the true motion (px)
      path: 'summary.{key}.all.fk_prediction_mae_px.median'
      format: '{:.3f}'
      if_missing: '—'
      if_null: '—'
  rows:
    - {label: "`paper` (the paper's tiles and RLS)", key: paper}
    - {label: '`tiles` (extended RLS)', key: tiles}
    - {label: '`rig` (rig model alone)', key: rig}
    - {label: '`hybrid` (default)', key: hybrid}
    - {label: 'exact parameters, tracked states (the tracking floor)', key: oracle}
    - {label: 'exact parameters, noise-free states (checks the protocol)', key: truth,
       format: '{:.1e}', cells: {'frames with an estimate (per seed)': {format: '{:,}'}}}
  note: >-
    Median over seeds of the mean absolute error per coordinate (Lx, Ly, Rx, Ry); '—': the
    arm never had parameters for the four initial states within the run. The paper's
    Table I (one target): see the headline table.

table_I_spread:
  source: results/image_error.json
  command: .venv/bin/python -m visuomotor_ros.experiments.accuracy
  row_header: coordinate
  columns:
    - header: hybrid, median (px)
      path: 'summary.hybrid.all.table_I_all_targets_px.median.{key}'
      format: '{:.3f}'
      if_null: '—'
      if_missing: '—'
    - header: min over seeds
      path: 'summary.hybrid.all.table_I_all_targets_px.min.{key}'
      format: '{:.3f}'
      if_null: '—'
      if_missing: '—'
    - header: max over seeds
      path: 'summary.hybrid.all.table_I_all_targets_px.max.{key}'
      format: '{:.3f}'
      if_null: '—'
      if_missing: '—'
    - header: paper (one target)
      path: 'paper_table_I_px.{key}'
      format: '{:.4f}'
    - {header: seeds, path: seeds, format: '{:d}'}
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
      if_missing: '—'
      if_null: '—'
    - header: orientation MAE (°)
      path: 'summary.{key}.all.orientation_mae_deg.median'
      format: '{:.3f}'
      if_missing: '—'
      if_null: '—'
    - header: translation error / motion, median
      path: 'summary.{key}.all.translation_error_over_motion_median.median'
      format: '{:.3f}'
      if_missing: '—'
      if_null: '—'
  rows:
    - {label: '`paper`', key: paper}
    - {label: '`tiles`', key: tiles}
    - {label: '`rig`', key: rig}
    - {label: '`hybrid` (default)', key: hybrid}
    - {label: 'exact parameters, tracked states', key: oracle}
  note: >-
    '—': the arm never had parameters for the four initial states within the run.

tracking_floor:
  source: results/image_error.json
  command: .venv/bin/python -m visuomotor_ros.experiments.accuracy
  row_header: run (position in `seeds`)
  columns:
    - header: tracked − true, mean absolute Lx, Ly, Rx, Ry (px)
      path: 'tracking_error_per_seed.{key}.mae_px'
      format: '{:.3f}'
      if_missing: not run
    - header: largest (px)
      path: 'tracking_error_per_seed.{key}.max_px'
      format: '{:.2f}'
      if_missing: not run
  rows:
    - {label: '1st', key: '0'}
    - {label: '2nd', key: '1'}
    - {label: '3rd', key: '2'}

servo_benchmark:
  source: results/servo_benchmark.json
  command: .venv/bin/python -m visuomotor_ros.experiments.servo_benchmark
  row_header: method
  columns:
    - {header: runs (starts × seeds), path: 'summary.{key}.runs', format: '{:d}'}
    - {header: success, path: 'summary.{key}.success_rate', format: '{:.0%}'}
    - header: iterations median / p90
      paths: ['summary.{key}.iterations_median', 'summary.{key}.iterations_p90']
      format: '{:.0f}'
      if_null: '—'
    - header: final pose error, median (p90)
      paths: ['summary.{key}.translation_mm_median', 'summary.{key}.rotation_deg_median',
              'summary.{key}.translation_mm_p90', 'summary.{key}.rotation_deg_p90']
      format: '{:.2f}'
      if_null: '—'
      template: '{0} mm / {1}° ({2} mm / {3}°)'
    - header: final image error, median (px)
      path: 'summary.{key}.final_error_px_median'
      format: '{:.2f}'
      if_null: '—'
  rows:
    - {label: '`hybrid` (learned, uncalibrated; Cauchy; the default)', key: hybrid}
    - {label: '`rig` (learned, uncalibrated; Cauchy)', key: rig}
    - {label: 'IBVS (calibrated)', key: ibvs}
    - {label: 'Broyden (uncalibrated)', key: broyden}
    - {label: "`hybrid`, the paper's single step", key: single_step}
  note: >-
    Iterations and errors are over the successful runs of each method.

servo_robust:
  source: results/servo_benchmark.json
  command: .venv/bin/python -m visuomotor_ros.experiments.servo_benchmark
  row_header: one of five targets mis-tracked, loss
  columns:
    - {header: runs (starts × seeds), path: 'summary.{key}.runs', format: '{:d}'}
    - {header: success, path: 'summary.{key}.success_rate', format: '{:.0%}'}
    - {header: each good target within tolerance, path: 'summary.{key}.each_within_tolerance_rate',
       format: '{:.0%}'}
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
  note: >-
    Our servo with the `hybrid` learner and the given loss.

bench_core:
  source: results/bench_core.json
  command: .venv/bin/python scripts/bench_core.py
  row_header: figure
  columns:
    - {header: measured, text: ''}
  rows:
    - {label: 'rank-1 update, RLS kernel, blocks of rows (µs)',
       path: kernel_block_us_per_update, format: '{:.3f}'}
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
    - {label: 'kernels: compilation with an empty cache / import from the cache (s)',
       paths: [compile.cold_import_s, compile.cached_import_s], format: '{:.1f}'}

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
    - {label: 'features → parameters (learner), second set: the probe on the parameters too',
       key: features_to_parameters_ms}
    - {label: 'features → goal in that second set', key: features_to_goal_watched_ms}

bench_latency_stages:
  source: results/bench_latency_stages.json
  command: make bench
  row_header: stage on the path (CPU ms, median)
  columns:
    - {header: 'warm (frames back to back)', path: ['stages', '{key}', cpu_ms, median],
       format: '{:.3f}'}
    - {header: 'cold (0.03 s idle before each frame)', source: results/bench_latency_stages_idle.json,
       path: ['stages', '{key}', cpu_ms, median], format: '{:.3f}'}
  rows:
    - {label: 'learner: take features (unpack_table)', key: 'learner: take features (unpack_table)'}
    - {label: 'learner: features_from_message', key: 'learner: features_from_message'}
    - {label: 'learner: parameter_rows', key: 'learner: parameter_rows'}
    - {label: 'learner: table_bytes (PARAMETERS, serialized)', key: 'learner: table_bytes (PARAMETERS, serialized)'}
    - {label: 'servo: take PARAMETERS (unpack_table)', key: 'servo: take PARAMETERS (unpack_table)'}
    - {label: 'servo: parameters_from_message', key: 'servo: parameters_from_message'}
    - {label: 'servo: step (Clock, in _now)', key: 'servo: step (Clock, in _now)'}
    - {label: 'servo: step (ParametersIn)', key: 'servo: step (ParametersIn)'}
    - {label: 'servo: goal serialized (pose_stamped_bytes)', key: 'servo: goal serialized (pose_stamped_bytes)'}
    - {label: 'path (sum of its stages)', key: 'path (sum of its stages)'}

bench_latency_hops:
  source: results/bench_latency_hops.json
  command: .venv/bin/python scripts/bench_latency.py --hops
  row_header: segment of a pass, nodes traced (ms)
  columns:
    - {header: median, path: ['hops_ms', '{key}', median], format: '{:.2f}'}
    - {header: p90, path: ['hops_ms', '{key}', p90], format: '{:.2f}'}
  rows:
    - {label: 'probe: publish, delivery to the learner', key: 'probe: publish, delivery to the learner'}
    - {label: 'learner: features taken to PARAMETERS sent', key: 'learner: features taken to PARAMETERS sent'}
    - {label: 'PARAMETERS: publish, delivery to the servo', key: 'PARAMETERS: publish, delivery to the servo'}
    - {label: 'servo: PARAMETERS taken and parsed', key: 'servo: PARAMETERS taken and parsed'}
    - {label: 'servo: decision to goal sent', key: 'servo: decision to goal sent'}
    - {label: 'goal: publish, delivery to the probe', key: 'goal: publish, delivery to the probe'}
    - {label: 'of it: learner: PARAMETERS publish call', key: 'of it: learner: PARAMETERS publish call'}
    - {label: 'of it: servo: goal publish call', key: 'of it: servo: goal publish call'}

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
       paths: [grasp_change_alarms, reexplore_seconds_sim], formats: ['{}', '{:.2f}']}
    - {label: 'after the grasp change: image error per iteration (px)',
       path: after_grasp_change.servo_image_errors_px, format: '{:.3g}', join: ' → '}
    - {label: 'after the grasp change: converged / iterations',
       paths: [after_grasp_change.servo_converged, after_grasp_change.servo_iterations],
       format: '{}'}
    - {label: 'after the grasp change: final pose error (mm, °)',
       path: after_grasp_change.final_pose_error_mm_deg, format: '{:.2f}'}
    - {label: 'exit codes', path: exit_codes, format: '{}'}
    - {label: 'WARN or ERROR lines in the logs', path: log_problem_counts, format: '{}'}

realtime:
  source: results/realtime.json
  command: >-
    .venv/bin/python scripts/soak.py --name realtime --mode hybrid --frames 18000 --width 640
    --height 480 --focal-length 500 --real-time-factor 1
  row_header: figure
  columns:
    - {header: value, text: ''}
  rows:
    - {label: 'stereo frames run / completed', paths: [frames_run, completed], format: '{:,}',
       thousands: true}
    - {label: 'wall / simulated seconds', paths: [wall_seconds, simulated_seconds],
       format: '{:.0f}'}
    - {label: 'bridge stereo frames per wall second (whole run, start-up included)',
       path: real_time.bridge_frames_per_wall_s, format: '{:.1f}'}
    - {label: 'the same over the sampled span, the graph up (goal ≥ 30)',
       path: real_time.bridge_frames_per_wall_s_sampled, format: '{:.2f}'}
    - {label: 'frames simulated time fell behind the wall clock',
       path: real_time.bridge_frames_behind, format: '{:,.0f}', thousands: true}
    - {label: 'CPU ms per stereo frame bridge / tracker / learner / servo (of 66.7)',
       paths: [cpu.whole.nodes.bridge.ms_per_frame, cpu.whole.nodes.tracker.ms_per_frame,
               cpu.whole.nodes.learner.ms_per_frame, cpu.whole.nodes.servo.ms_per_frame],
       format: '{:.1f}'}
    - {label: 'CPU s the host took from the cores (steal): in all / worst sample period',
       paths: [cpu.whole.steal.cpu_s, real_time.steal_worst_sample_s], format: '{:.1f}'}
    - {label: 'WARN / ERROR lines bridge / tracker / learner / servo',
       paths: [log_problems.bridge, log_problems.tracker, log_problems.learner,
               log_problems.servo], format: '{}'}
    - {label: "tracker's stereo pairs / frames the learner learned",
       paths: [real_time.tracker_pairs_processed, real_time.frames_learned],
       format: '{:,.0f}', thousands: true}
    - {label: 'share of the pairs learned (goal ≥ 95 %)', path: real_time.learned_share,
       scale: 100.0, format: '{:.2f} %'}
    - {label: 'exit codes bridge / tracker / learner / servo',
       paths: [exit_codes.bridge, exit_codes.tracker, exit_codes.learner, exit_codes.servo],
       format: '{}'}
