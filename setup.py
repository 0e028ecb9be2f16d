from glob import glob

from setuptools import find_packages, setup

package_name = "carry_follower"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages",
         ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/dds", glob("dds/*.xml")),
        ("share/" + package_name + "/foxglove", glob("foxglove/*.json")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="carry_follower maintainers",
    maintainer_email="maintainers@carry-follower.dev",
    description="Receding-horizon follower for cooperative carrying",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "leader_sim = carry_follower.nodes.leader_sim:main",
            "follower_sim = carry_follower.nodes.follower_sim:main",
            "carry_world = carry_follower.nodes.carry_world:main",
            "follower_controller = carry_follower.nodes.follower_controller:main",
            "fault_relay = carry_follower.nodes.fault_relay:main",
            "twist_player = carry_follower.nodes.twist_player:main",
            "carry_guard = carry_follower.nodes.carry_guard:main",
            "recorder = carry_follower.nodes.recorder:main",
            "run_scenario = carry_follower.tools.run_scenario:main",
            "analyze_bag = carry_follower.tools.analyze_bag:main",
            "replay_bag = carry_follower.tools.replay_bag:main",
            "teleop_keyboard = carry_follower.tools.teleop_keyboard:main",
            "lifecycle = carry_follower.tools.lifecycle:main",
            "live_view = carry_follower.tools.live_view:main",
            "reproduce = carry_follower.analysis.reproduce:main",
            "robustness = carry_follower.tools.robustness:main",
            "sweep = carry_follower.analysis.sweep:main",
        ],
    },
)
