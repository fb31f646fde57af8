"""Job graphs and the executors that run them: ``vep experiment``'s stages as jobs.

A :class:`Job` is a named call of a module-level function on plain data (config dicts,
paths), with the jobs it depends on and the resources it needs (:class:`Resources`), so
that it can run in this process or in another one, on another machine. A
:class:`JobGraph` holds jobs in the order they were added; a job's dependencies must be
added before it, so that order is a topological one and the graph has no cycle by
construction.

Two executors run a graph:

- :class:`LocalExecutor` runs the jobs one after another in this process, in the graph's
  order; the first failure propagates, as in a script.
- :class:`RayExecutor` runs independent jobs in parallel on Ray (an embedded Ray on this
  machine, or a cluster), each with the CPUs, GPUs and memory it asks for; a failed or
  killed job is retried (it resumes from its own checkpoints), a job failing for good
  stops its dependants while the rest of the graph goes on, each job writes its output to
  its own log file, and a table of every job ends the run.

A job makes its own outputs its completion markers: run again, a finished job returns at
once, an interrupted one resumes. The executors add no state of their own to that.
"""

# re-exported (`X as X`) from the modules, whose __all__ name the public ones
from .graph import Job as Job
from .graph import JobGraph as JobGraph
from .graph import JobResult as JobResult
from .graph import JobsFailedError as JobsFailedError
from .graph import LocalExecutor as LocalExecutor
from .graph import Resources as Resources
from .graph import job_threads as job_threads
from .graph import raise_for_failures as raise_for_failures
from .graph import summary_table as summary_table
from .ray_executor import RAY_DEFAULTS as RAY_DEFAULTS
from .ray_executor import MissingExtraError as MissingExtraError
from .ray_executor import RayExecutor as RayExecutor
from .ray_executor import check_ray_settings as check_ray_settings
from .ray_executor import check_reachable as check_reachable
from .ray_executor import import_ray as import_ray
from .ray_executor import init_ray as init_ray

__all__ = [
    "RAY_DEFAULTS",
    "Job",
    "JobGraph",
    "JobResult",
    "JobsFailedError",
    "LocalExecutor",
    "MissingExtraError",
    "RayExecutor",
    "Resources",
    "check_ray_settings",
    "check_reachable",
    "import_ray",
    "init_ray",
    "job_threads",
    "raise_for_failures",
    "summary_table",
]
