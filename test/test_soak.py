"""A short soak: the real node graph explores for 2 000 frames with a tiny tile store.

Runs ``scripts/soak.py`` (the command that makes ``results/soak.json``) as a
process: bridge, tracker, learner and servo as their console scripts, the
bridge at twice real time (320x240; as fast as it can, it runs the 2 000 frames
in a second or two, too short to sample memory), the learner's tile store capped at 256
tiles so that its least-recently-used eviction works during the run. The
checks read the soak's JSON: tiles never above the cap, tiles evicted, no
ERROR line in any node's log, every node exiting 0 after SIGINT, and each
node's resident memory growing over the second half by less than the largest
growth measured plus a stated margin (``MEASURED_MB``, ``MARGIN_MB``). Nothing
here asserts a rate or a duration.
"""

import json
import os
import subprocess
import sys

from conftest import node_executable

SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'scripts', 'soak.py')
FRAMES = 2000
CAPACITY = 256
#: Largest second-half growth of a node's resident memory measured in this test (MB: 5.3-6.0,
#: the learner, whose pooled bootstrap buffers grow towards their bound of 256 tiles x 2
#: cameras x 16 KB = 8.4 MB; the other nodes <= 0.14) and the margin allowed above it (a
#: leak of one 320x240 stereo pair per frame would add ~460 MB over the second half).
MEASURED_MB = 6.0
MARGIN_MB = 3.0
GROWTH_MB = MEASURED_MB + MARGIN_MB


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
    growth = {name: memory['second_half_growth_mb'] for name, memory in soak['memory'].items()}
    print('second-half memory growth (MB): %s; allowed < %.1f MB = %.1f measured + %.1f margin'
          % ({k: None if v is None else round(v, 2) for k, v in growth.items()}, GROWTH_MB,
             MEASURED_MB, MARGIN_MB))
    for name, memory in soak['memory'].items():
        assert memory['second_half_growth_mb'] is not None, name
        assert memory['second_half_growth_mb'] < GROWTH_MB, (name, memory)
    assert run.returncode == 0, run.stdout[-3000:]
