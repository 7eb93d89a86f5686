"""The planner service: ``agentvln serve planner``."""

from agentvln.services.planner.settings import PlannerSettings
from agentvln.services.planner.skills import skills
from agentvln.services.planner.state import planner_lifespan
from agentvln.shared.service import Service

SERVICE = Service(name="planner", skills=skills, settings=PlannerSettings, lifespan=planner_lifespan,
                  description="costmap planning and motion: navigate, move, stop")
