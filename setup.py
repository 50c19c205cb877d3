"""Packaging for visuomotor_ros (ament_python)."""

from glob import glob
import os

from setuptools import find_packages, setup

PACKAGE = 'visuomotor_ros'


def tree(folder):
    """Return data_files entries installing ``folder`` under share/, keeping sub-folders."""
    entries = []
    for root, _, files in os.walk(folder):
        if files:
            entries.append((os.path.join('share', PACKAGE, root),
                            [os.path.join(root, f) for f in sorted(files)]))
    return entries


setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/launch', glob('launch/*.launch.py')),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml') + glob('config/*.xml')),
    ] + tree('sim'),
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='visuomotor_ros maintainers',
    maintainer_email='maintainers@visuomotor-ros.invalid',
    description='Uncalibrated, learned 6-DOF visual servoing (the visuomotor function).',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'bridge = visuomotor_ros.nodes.bridge:main',
            'tracker = visuomotor_ros.nodes.tracker:main',
            'learner = visuomotor_ros.nodes.learner:main',
            'servo = visuomotor_ros.nodes.servo:main',
            'visualizer = visuomotor_ros.nodes.visualizer:main',
            'learn_from_bag = visuomotor_ros.learn_from_bag:main',
        ],
    },
)
