"""ament_python packaging of slam_py."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'slam_py'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench', 'bench.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*_launch.py')),
        ('share/' + package_name + '/data/mit-csail', glob('data/mit-csail/*')),
    ],
    install_requires=['setuptools'],
    # slam_py tune's plots, and its Ray backend (slam_py tune/replay --ray)
    extras_require={'tune': ['matplotlib>=3.5'], 'ray': ['ray>=2.9']},
    zip_safe=True,
    maintainer='slam_py developers',
    maintainer_email='slam_py@example.com',
    description='2D LiDAR SLAM in Python, a drop-in replacement for slam_toolbox.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'async_slam_toolbox_node = slam_py.ros.node:main_async',
            'sync_slam_toolbox_node = slam_py.ros.node:main_sync',
            'localization_slam_toolbox_node = slam_py.ros.localization:main_localization',
            'slam_py = slam_py.cli:main',
            'synthetic_scan_publisher = slam_py.ros.sim_publisher:main',
        ],
    },
)
