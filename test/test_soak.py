"""A short soak: the real node graph explores for 2 000 frames with a tiny tile store.

Runs ``scripts/soak.py`` (the command that makes ``results/soak.json``) as a
process: bridge, tracker, learner and servo as their console scripts, the
bridge at twice real time (320x240; as fast as it can, it runs the 2 000
frames in a second or two, too short to sample memory), the learner's tile
store capped at 256 tiles so that its least-recently-used eviction works
during the run (most frames need more tiles than that: they are learned in
part). The checks read the soak's JSON: tiles never above the cap, tiles
evicted, no features refused by the learner, no ERROR line in any node's log,
every node exiting 0 after SIGINT, and each node's resident memory growing
over the second half by less than a stated margin above the largest growth
measured (bridge, tracker, servo) or above what the learner's tiles may hold
(``LEARNER_BOUND_MB``, from the learner's own ``memory_bound_bytes``).
Nothing here asserts a rate or a duration.
"""

import json
import os
import subprocess
import sys

from conftest import load_script, node_executable

from visuomotor_ros.core.learner import VisuomotorLearner

SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'scripts', 'soak.py')
FRAMES = 2000
CAPACITY = 256
#: Largest second-half growth of the resident memory of the bridge, tracker and servo measured
#: in this test (MB, <= 0.43) and the margin allowed above it and above the learner's bound
#: (a leak of one 320x240 stereo pair per frame would add ~460 MB over the second half).
MEASURED_MB = 0.5
MARGIN_MB = 3.0
#: The learner may grow by what its tiles may hold (the banks' pages are touched as tiles
#: fill, the bootstrap buffers grow to one per slot; measured 5.3-10.5 MB against 13.2 MB).
LEARNER_BOUND_MB = VisuomotorLearner(mode='extended',
                                     capacity=CAPACITY).memory_bound_bytes() / 2.0**20


def test_short_soak_keeps_memory_bounded_and_evicts_tiles(tmp_path, ros_env):
    assert node_executable('learner')
    command = [sys.executable, SCRIPT, '--frames', str(FRAMES), '--capacity', str(CAPACITY),
               '--real-time-factor', '2', '--checkpoint-period', '5', '--sample-period', '1',
               '--progress-period', '10', '--results', str(tmp_path),
               '--log-dir', str(tmp_path / 'logs')]
    run = subprocess.run(command, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, timeout=600)
    print(run.stdout[-3000:])
    with open(tmp_path / 'soak.json') as stream:
        soak = json.load(stream)
    assert soak['completed'] and soak['frames_run'] >= FRAMES, run.stdout[-3000:]
    assert soak['exit_codes'] == {name: 0 for name in ('bridge', 'tracker', 'learner',
                                                       'servo')}
    errors = [line for lines in soak['log_problem_examples'].values() for line in lines
              if '[WARN]' not in line]
    assert not errors, errors
    assert all('[WARN]' in kind.split(': ', 1)[1] for kind in soak['log_problem_kinds']), \
        soak['log_problem_kinds']
    tiles = soak['tiles']
    assert tiles['max_held'] == CAPACITY  # the store filled up ...
    assert all(t['tiles_held'] is None or t['tiles_held'] <= CAPACITY
               for t in soak['timeline'])  # ... and never went beyond its cap
    evicted = tiles['evicted_from_diagnostics']
    if evicted is None:
        evicted = tiles['evicted_from_checkpoints_lower_bound']
    assert evicted > 0, tiles
    assert soak['learner_final']['frames_learned'] > 0
    # No frame refused: one that needs more tiles than the store holds is learned in part.
    assert soak['learner_final']['features_rejected'] == 0, soak['learner_final']
    growth = {name: memory['second_half_growth_mb'] for name, memory in soak['memory'].items()}
    allowed = {name: (LEARNER_BOUND_MB if name == 'learner' else MEASURED_MB) + MARGIN_MB
               for name in growth}
    print('second-half memory growth (MB): %s; allowed < %s (measured or bound + %.1f margin)'
          % ({k: None if v is None else round(v, 2) for k, v in growth.items()},
             {k: round(v, 1) for k, v in allowed.items()}, MARGIN_MB))
    for name, memory in soak['memory'].items():
        assert memory['second_half_growth_mb'] is not None, name
        assert memory['second_half_growth_mb'] < allowed[name], (name, memory)
    # The machine's busy time split: the nodes, this script, the host's steal and the rest.
    cpu = soak['cpu']['whole']
    parts = cpu['graph']['cpu_s'] + cpu['monitor']['cpu_s'] + cpu['steal']['cpu_s']
    assert cpu['steal']['cpu_s'] >= 0.0 and all(t['steal_s'] >= 0.0 for t in soak['timeline'])
    assert 0.0 <= soak['real_time']['steal_worst_sample_s'] <= cpu['steal']['cpu_s'] + 0.01
    assert abs(parts + cpu['others']['cpu_s'] - cpu['machine']['cpu_s']) < 0.01 or (
        cpu['others']['cpu_s'] == 0.0 and parts >= cpu['machine']['cpu_s'] - 0.01), cpu
    assert run.returncode == 0, run.stdout[-3000:]


def test_machine_times_read_busy_and_steal_from_the_cpu_line():
    soak = load_script(SCRIPT, 'soak_script')
    tick = os.sysconf('SC_CLK_TCK')
    # user nice system idle iowait irq softirq steal (guest values after them are in user)
    line = 'cpu  %d 20 30 4000 500 6 7 80 3 0\n' % (100 * tick)
    busy, steal = soak.machine_cpu_seconds(line)
    assert busy == (100 * tick + 20 + 30 + 6 + 7 + 80) / tick and steal == 80 / tick
    busy, steal = soak.machine_cpu_seconds()   # this machine's, now
    assert 0.0 <= steal <= busy
