"""The annotated stereo picture of the overlay topic, drawn with OpenCV (no rclpy).

:func:`draw_overlay` puts the left and right images side by side under a
one-line status band and draws, per target: the tracked features (green
circle and the target id), the goal features (red square), the features the
learner predicts after the servo's commanded step (yellow ring) and the
error vector from the current to the goal features (cyan arrow).
:func:`status_line` writes the band's text from the servo's status values.
"""

import cv2
import numpy as np

#: BGR colours of what is drawn.
COLOURS = {'current': (60, 220, 60), 'goal': (40, 40, 235), 'predicted': (0, 220, 255),
           'error': (255, 230, 0), 'text': (255, 255, 255), 'band': (32, 32, 32)}
#: Height of the status band (px).
BAND = 26
_SHIFT = 4  # sub-pixel bits of OpenCV's drawing: coordinates in 1/16 px
_ONE = 1 << _SHIFT


def _point(x, y, offset):
    return int(round((x + offset) * _ONE)), int(round((y + BAND) * _ONE))


def _valid(point):
    return point is not None and np.all(np.isfinite(point))


def _text(canvas, text, origin, colour, scale=0.45):
    """Write ``text`` with a dark outline, readable on any background."""
    cv2.putText(canvas, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3,
                cv2.LINE_AA)
    cv2.putText(canvas, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _legend(canvas, right_edge):
    """Write the legend, each entry in its colour, ending at ``right_edge``."""
    entries = (('tracked (id)', 'current'), ('goal', 'goal'),
               ('predicted after the step', 'predicted'), ('error', 'error'))
    sizes = [cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.42, 1)[0][0] for text, _ in
             entries]
    x = right_edge - sum(sizes) - 14 * len(entries)
    for (text, kind), size in zip(entries, sizes):
        cv2.putText(canvas, text, (x, BAND - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    COLOURS[kind], 1, cv2.LINE_AA)
        x += size + 14


def status_line(values):
    """Return the status text from the servo's ``servo/status`` values (dict of str)."""
    if not values:
        return 'servo: no status yet'
    text = 'servo (%s mode): %s' % (values.get('mode', '?'), values.get('state', '?'))
    hold = values.get('hold', '')
    if hold and hold != values.get('state'):
        text += ' (%s)' % hold
    return text + ' | error %s px | iteration %s | targets %s/%s' % (
        values.get('image_error_px', 'nan'), values.get('iteration', '0'),
        values.get('targets', '0'), values.get('goal_targets', '0'))


def draw_overlay(left, right, current=None, goal=None, predicted=None, status=''):
    """Return the annotated side-by-side picture (BGR).

    Parameters
    ----------
    left, right : array of uint8, shape (H, W, 3)
        The two images, BGR, of the same size.
    current, goal, predicted : mapping, optional
        ``{target_id: (Lx, Ly, Rx, Ry)}`` (px): tracked, goal and predicted
        features; NaN coordinates are not drawn.
    status : str
        The one-line status.

    Returns
    -------
    array of uint8, shape (H + BAND, 2 W, 3)
    """
    canvas = _side_by_side(left, right)
    width = canvas.shape[1] // 2
    current, goal, predicted = current or {}, goal or {}, predicted or {}
    for camera, offset in ((0, 0), (1, width)):
        def at(features, i):
            value = features.get(i)
            return None if value is None else np.asarray(value, float)[2 * camera:2 * camera + 2]
        _draw_errors(canvas, current, goal, at, offset)
        _draw_features(canvas, current, goal, predicted, at, offset)
    cv2.putText(canvas, status, (6, BAND - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, COLOURS['text'],
                1, cv2.LINE_AA)
    _legend(canvas, 2 * width - 4)
    return canvas


def _side_by_side(left, right):
    """Return the canvas (H + BAND, 2 W, 3): the status band over the two images, a divider.

    Raises ``ValueError`` unless ``left`` and ``right`` are uint8 images (H, W, 3) of one size.
    """
    left, right = np.asarray(left), np.asarray(right)
    if left.shape != right.shape or left.ndim != 3 or left.shape[2] != 3 \
            or left.dtype != np.uint8:
        raise ValueError('left and right must be uint8 images (H, W, 3) of one size, got %s '
                         'and %s' % (left.shape, right.shape))
    height, width = left.shape[:2]
    canvas = np.empty((height + BAND, 2 * width, 3), dtype=np.uint8)
    canvas[:BAND] = COLOURS['band']
    canvas[BAND:, :width] = left
    canvas[BAND:, width:] = right
    cv2.line(canvas, (width, BAND), (width, height + BAND - 1), COLOURS['band'], 1)
    return canvas


def _draw_errors(canvas, current, goal, at, offset):
    """Draw the error arrows (cyan) from each target's tracked to its goal point, if > 0.5 px.

    ``at(features, i)`` is target i's point (2,) in this camera (None: not there);
    ``offset`` the camera's column on the canvas.
    """
    for i in sorted(set(current) & set(goal)):
        a, b = at(current, i), at(goal, i)
        if _valid(a) and _valid(b) and np.hypot(*(b - a)) > 0.5:
            tip = min(0.5, 8.0 / np.hypot(*(b - a)))  # an 8 px arrowhead
            cv2.arrowedLine(canvas, _point(*a, offset), _point(*b, offset), COLOURS['error'],
                            1, cv2.LINE_AA, _SHIFT, tip)


def _draw_features(canvas, current, goal, predicted, at, offset):
    """Draw one camera's goals (red squares), predictions (yellow rings), tracked points and ids.

    ``at`` and ``offset`` as in :func:`_draw_errors`; the ids last, over the lines.
    """
    for i in sorted(goal):
        p = at(goal, i)
        if _valid(p):
            x, y = _point(*p, offset)
            cv2.rectangle(canvas, (x - 6 * _ONE, y - 6 * _ONE), (x + 6 * _ONE, y + 6 * _ONE),
                          COLOURS['goal'], 1, cv2.LINE_AA, _SHIFT)
    for i in sorted(predicted):
        p = at(predicted, i)
        if _valid(p):
            cv2.circle(canvas, _point(*p, offset), 9 * _ONE, COLOURS['predicted'], 1,
                       cv2.LINE_AA, _SHIFT)
    for i in sorted(current):
        p = at(current, i)
        if _valid(p):
            cv2.circle(canvas, _point(*p, offset), 4 * _ONE, COLOURS['current'], -1,
                       cv2.LINE_AA, _SHIFT)
    for i in sorted(current):
        p = at(current, i)
        if _valid(p):
            _text(canvas, str(i), (int(p[0] + offset) - 16, int(p[1] + BAND) + 16),
                  COLOURS['current'])
