"""Limits: the caps one job may reach, checked before anything proportional to them is allocated.

One definition: the service builds it from its settings, the CLI uses the defaults, and the
readers and the pipeline check against it as early as each number is known.
"""

from pydantic import BaseModel, ConfigDict, Field

from worker.errors import LimitExceeded
from worker.params import MAX_RESOLUTION, MIN_RESOLUTION


class Limits(BaseModel):
    """Caps of one job; every count is checked where it is first known."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_vertices: int = Field(
        2_000_000, ge=1, description="Vertices per job, over all mesh parts, checked before voxelizing."
    )
    max_triangles: int = Field(4_000_000, ge=1, description="Triangles per job.")
    max_joints: int = Field(1024, ge=1, description="Joints per skeleton.")
    max_nodes: int = Field(100_000, ge=1, description="Nodes of a glTF scene graph.")
    max_resolution: int = Field(
        MAX_RESOLUTION, ge=MIN_RESOLUTION, le=MAX_RESOLUTION, description="Highest resolution a job may ask."
    )
    max_job_memory_mb: int = Field(
        8192,
        ge=256,
        description="Estimated memory of one job, in MiB; a bigger job fails at once, naming a resolution that fits.",
    )

    def check(self, what: str, value: int, cap_name: str) -> None:
        """Raise LimitExceeded when `value` (a count of `what`) is over the cap `cap_name`."""
        cap = getattr(self, cap_name)
        if value > cap:
            raise LimitExceeded(f"the asset has {value:,} {what}; this service accepts at most {cap:,}")

    def check_resolution(self, resolution: int) -> None:
        if resolution > self.max_resolution:
            raise LimitExceeded(f"params.resolution: at most {self.max_resolution} on this service, got {resolution}")
