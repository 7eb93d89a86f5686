"""A small skill service that shows every part of the framework: run it with

    agentvln router &
    agentvln serve examples/demo_service.py:SERVICE
    agentvln skills call demo/add '{"a": 2, "b": 40}'

The tests and benchmarks serve it too.
"""

from __future__ import annotations

import os
import time

import numpy as np
from pydantic import BaseModel, Field

from agentvln.shared.arrays import NDArray
from agentvln.shared.messages import CameraIntrinsics, Pose, RGBDFrame
from agentvln.shared.service import Service
from agentvln.shared.skills import SkillContext, SkillError, SkillSet, Tau

skills = SkillSet("demo")


class AddRequest(BaseModel):
    a: float
    b: float


class AddResult(BaseModel):
    sum: float
    pid: int = Field(description="process that answered")


@skills.skill(tau=Tau.PERCEPTION)
async def add(request: AddRequest) -> AddResult:
    """Add two numbers (the smallest possible skill)."""
    return AddResult(sum=request.a + request.b, pid=os.getpid())


class FrameRequest(BaseModel):
    width: int = Field(default=640, gt=0, le=4096)
    height: int = Field(default=480, gt=0, le=4096)


@skills.skill(tau=Tau.PERCEPTION)
def frame(request: FrameRequest) -> RGBDFrame:
    """A synthetic RGB-D frame of the requested size (a blocking handler: runs on a worker thread)."""
    h, w = request.height, request.width
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = np.arange(w, dtype=np.uint8)[None, :]
    depth = np.broadcast_to(np.linspace(0.5, 5.0, h, dtype=np.float32)[:, None], (h, w)).copy()
    return RGBDFrame(seq=0, stamp=time.time(), intrinsics=CameraIntrinsics.from_hfov(w, h), pose=Pose(),
                     rgb=rgb, depth=depth)


class EchoRequest(BaseModel):
    data: NDArray


class EchoResult(BaseModel):
    data: NDArray
    checksum: int


@skills.skill(tau=Tau.PERCEPTION)
async def echo(request: EchoRequest) -> EchoResult:
    """Return the array it was sent, with a byte checksum."""
    return EchoResult(data=request.data, checksum=int(request.data.view(np.uint8).sum()))


class WaitRequest(BaseModel):
    seconds: float = Field(ge=0, le=600)
    tick: float = Field(default=0.1, gt=0, le=10)


class WaitProgress(BaseModel):
    elapsed: float = Field(description="seconds waited so far")


class WaitResult(BaseModel):
    reason: str = Field(description="reached | cancelled")
    waited: float


@skills.skill(tau=Tau.PLANNING)
async def wait(request: WaitRequest, ctx: SkillContext) -> WaitResult:
    """Wait for a while, publishing progress each tick; cancellable (the shape of a planning skill)."""
    start = time.monotonic()
    while (elapsed := time.monotonic() - start) < request.seconds:
        ctx.progress(WaitProgress(elapsed=elapsed))
        if await ctx.wait_cancelled(min(request.tick, request.seconds - elapsed)):
            return WaitResult(reason="cancelled", waited=time.monotonic() - start)
    return WaitResult(reason="reached", waited=time.monotonic() - start)


class FailRequest(BaseModel):
    kind: str = Field(default="bug", description="bug: an unexpected exception | domain: a SkillError")


@skills.skill(tau=Tau.PERCEPTION)
async def fail(request: FailRequest) -> AddResult:
    """Fail on purpose: a bug becomes a skill_failed reply, a SkillError its own code. The service lives on."""
    if request.kind == "domain":
        raise SkillError("target_not_visible", "nothing matches that description")
    raise ZeroDivisionError("division by zero, on purpose")


SERVICE = Service(name="demo", skills=skills, description="framework demo skills")
