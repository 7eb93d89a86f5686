"""The real-robot body service: ``agentvln serve robot``."""

from agentvln.services.robot.settings import RobotSettings
from agentvln.services.robot.skills import skills
from agentvln.services.robot.state import robot_lifespan
from agentvln.shared.service import Service

SERVICE = Service(name="robot", skills=skills, settings=RobotSettings, lifespan=robot_lifespan,
                  description="a real robot body: RealSense frames, ROS 2 odometry and velocity over zenoh-bridge-ros2dds")
