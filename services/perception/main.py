"""The perception service: ``agentvln serve perception``."""

from agentvln.services.perception.settings import PerceptionSettings
from agentvln.services.perception.skills import skills
from agentvln.services.perception.state import perception_lifespan
from agentvln.shared.service import Service

SERVICE = Service(name="perception", skills=skills, settings=PerceptionSettings, lifespan=perception_lifespan,
                  description="depth + pose -> occupancy map, candidate waypoints as visual prompts, QD-PCoT answers")
