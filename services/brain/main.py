"""The brain service: ``agentvln serve brain``."""

from agentvln.services.brain.settings import BrainSettings
from agentvln.services.brain.skills import skills
from agentvln.services.brain.state import brain_lifespan
from agentvln.shared.service import Service

SERVICE = Service(name="brain", skills=skills, settings=BrainSettings, lifespan=brain_lifespan,
                  description="the POSMDP decision loop: tasks, prompts, policy backends, skill dispatch")
