# Where ROS 2 is installed, build and test the packages the ROS way too:
# colcon build + colcon test on ROS 2 Jazzy (Ubuntu 24.04).
name: ros2-jazzy
on:
  push:
  pull_request:
jobs:
  colcon:
    runs-on: ubuntu-24.04
    container:
      image: ubuntu:noble
    steps:
      - uses: actions/checkout@v4
        with:
          path: src/ltdm
      - uses: ros-tooling/setup-ros@v0.7
        with:
          required-ros-distributions: jazzy
      - name: Python dependencies that rosdep does not package
        run: |
          apt-get update
          apt-get install -y python3-pip python3-pytest python3-hypothesis python3-scipy python3-matplotlib python3-yaml
          pip3 install --break-system-packages mujoco mcap mcap-ros2-support rosbags zstandard lz4 pytest-timeout
      - name: rosdep, colcon build
        shell: bash
        run: |
          source /opt/ros/jazzy/setup.bash
          rosdep update
          rosdep install --from-paths src --ignore-src -y --skip-keys "python3-mujoco-pip python3-rosbags-pip"  # the pip line above has them
          colcon build --symlink-install --event-handlers console_direct+
      - name: colcon test (the node tests over real DDS)
        shell: bash
        env:
          ROS_AUTOMATIC_DISCOVERY_RANGE: LOCALHOST
          ROS_DOMAIN_ID: "42"
        run: |
          source /opt/ros/jazzy/setup.bash
          source install/setup.bash
          cd src/ltdm && python3 -m pytest -q tests
