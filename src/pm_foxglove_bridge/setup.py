from setuptools import find_packages, setup

package_name = 'pm_foxglove_bridge'

# ament_python layout (as ros2/demos demo_nodes_py).  Run-time dependencies are
# declared in package.xml (rosdep keys) and pinned for pip in requirements.txt;
# install_requires stays ROS-style so pip never looks the sibling packages up
# on an index.  Paths are relative to this directory (pip and colcon run here).
setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='pm-ilc maintainers',
    maintainer_email='pm-ilc@example.com',
    description=('A live view of a trial: its topics served over the Foxglove WebSocket '
                 'protocol, and the layout that plots them.'),
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'pm_foxglove_bridge = pm_foxglove_bridge.bridge_node:main',
            'pm_foxglove_layout = pm_foxglove_bridge.layout:main',
        ],
    },
)
