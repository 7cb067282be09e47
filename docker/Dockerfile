# ccisac on a stock ROS 2 Jazzy image: `ros2 run <pkg> <exe>` works inside.
# Build from the repository root:  docker build -f docker/Dockerfile -t ccisac .
# (Not built in this project's CI: its machines have no Docker engine; see docker/README.md.)
FROM ros:jazzy-ros-base

SHELL ["/bin/bash", "-o", "pipefail", "-c"]
ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 PIP_BREAK_SYSTEM_PACKAGES=1

# The Python libraries the nodes and tools import that ROS does not provide. Their
# versions come from requirements.lock (the project's one pin file); the ROS pins in it
# (ros-jazzy-* wheels) and the venv's build tools are replaced here by the image's own
# ROS install, colcon and rosdep.
ARG PIP_RUNTIME="numpy scipy torch opencv-python-headless matplotlib mcap rosbags tqdm zstandard lz4 filterpy onnx onnxruntime dask distributed bokeh foxglove-sdk"

RUN apt-get update \
 && apt-get install -y --no-install-recommends python3-pip \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /ws
COPY requirements.lock /ws/requirements.lock
# Every runtime package must be pinned in requirements.lock; its pins also constrain
# the transitive dependencies (ros-*/colcon lines dropped: the image has its own).
RUN for p in ${PIP_RUNTIME}; do grep -i "^${p}==" requirements.lock || { echo "${p} not pinned"; exit 1; }; done \
      > /tmp/runtime.txt \
 && grep -vE '^(#|ros-|colcon-)' requirements.lock > /tmp/constraints.txt \
 && python3 -m pip install --ignore-installed -r /tmp/runtime.txt -c /tmp/constraints.txt

COPY ros_ws/src /ws/src
# rosdep resolves the ROS keys of the package.xml files (launch, launch_ros, ros2launch, the message
# packages, ...); the Python keys that pip already satisfied from the pins are skipped so that one version
# of each library is installed, and so are the test-only keys (the image runs the graph, not the tests).
RUN source /opt/ros/jazzy/setup.bash \
 && apt-get update \
 && rosdep install --from-paths src --ignore-src -y --skip-keys "python3-pytest python3-numpy python3-scipy python3-opencv python3-matplotlib python3-tqdm python3-torch python3-hypothesis python3-rosbags-pip python3-filterpy-pip python3-websockets" \
 && rm -rf /var/lib/apt/lists/* \
 && colcon build --base-paths src

# Every shell and `docker run ... ros2 run` sees the workspace.
RUN sed -i 's|^exec "\$@"|source /ws/install/setup.bash\nexec "$@"|' /ros_entrypoint.sh \
 && echo "source /ws/install/setup.bash" >> /root/.bashrc
CMD ["bash"]
