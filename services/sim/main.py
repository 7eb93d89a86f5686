"""The simulator service: ``agentvln serve sim``."""

from agentvln.services.sim.settings import SimSettings
from agentvln.services.sim.skills import skills
from agentvln.services.sim.state import sim_lifespan
from agentvln.shared.service import Service

SERVICE = Service(name="sim", skills=skills, settings=SimSettings, lifespan=sim_lifespan,
                  description="the robot body in simulation: procedural apartments rendered with MuJoCo")
