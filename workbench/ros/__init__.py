"""ROS without a ROS installation: the message codec (`messages`), the topic map (`topics`), bag files (`bagfile`)
and live ROS 2 topics over DDS (`dds`), shared by the bag and live sources, the output sinks, the recorder and the
player."""


class DdsError(Exception):
    """The DDS network cannot be joined or a topic cannot be made (workbench.ros.dds); the message says which and
    why. Here, apart from the DDS binding, so that the CLI can catch it without importing that binding."""
