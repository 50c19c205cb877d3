"""Locate the package's installed data files (URDF, YAML) in every layout.

Three layouts occur: a ``colcon build`` install (found through the ament index
once ``install/setup.bash`` is sourced), a plain ``pip install`` (data files
under ``<prefix>/share/visuomotor_ros``) and a source checkout or editable
install (the files next to the package).
"""

import os
import sys

PACKAGE = 'visuomotor_ros'


def share_directory():
    """Return the package's share directory, whichever way it was installed.

    Raises
    ------
    FileNotFoundError
        If no layout holds the package's data files.
    """
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(get_package_share_directory(PACKAGE))
    except (ImportError, LookupError, KeyError, ValueError, OSError):
        pass
    source_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    candidates.append(source_root)
    candidates.append(os.path.join(sys.prefix, 'share', PACKAGE))
    for path in candidates:
        if os.path.isfile(os.path.join(path, 'package.xml')):
            return path
    raise FileNotFoundError(
        'cannot find the share directory of %s; looked in: %s' % (PACKAGE, ', '.join(candidates)))


def share_file(*parts):
    """Return the path of a data file below the share directory, e.g. ``('sim', 'wam.urdf')``."""
    path = os.path.join(share_directory(), *parts)
    if not os.path.exists(path):
        raise FileNotFoundError('data file not found: %s' % path)
    return path
