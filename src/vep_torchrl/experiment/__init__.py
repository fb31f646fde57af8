"""``vep experiment``: the paper's transfer experiment as one resumable pipeline.

One YAML names the benchmark (``atari`` shooters or ``nav``, city navigation), the source
(train) games or cities, the target (test) ones, the methods, the seeds and the budgets.
The runner then

0. with ``behaviour`` (Atari), trains a PPO agent per game whose data an agent plays
   (``vep train``, into ``RUN/behaviour/<game>``): policies in ``collect`` (and
   ``diagnostics``) naming ``run: behaviour`` play with that game's agent, e.g. a mixture
   of an epsilon-greedy final agent, an earlier snapshot (``checkpoint: FRAMES``) and
   uniform-random play, the suboptimal demonstrations of agents that try the task;
1. collects suboptimal data on the train games (``vep collect``) into ``RUN/data``;
2. adds Monte Carlo values (paper Eq. 3; the authors' per-reward-segment Atari values);
3. pretrains one encoder per pretraining method (``vep``, ``tcn``, ``vip``, ``som``,
   ``vr``, ...) into ``RUN/pretrain/<method>``, or with ``pretrain_per_seed`` one per
   (method, seed) into ``RUN/pretrain/<method>/seed_<s>``;
4. trains PPO for every (method, game, seed) into ``RUN/train/<method>/<game>/seed_<s>``,
   on its method's encoder (with ``pretrain_per_seed``, its seed's);
   ``random`` (frozen random encoder) and ``e2e`` (trained end to end) need no pretraining;
5. with ``diagnostics``, collects held-out data of every game (another seed) into
   ``RUN/eval_data`` and diagnoses each pretrained encoder and the random one there
   (``vep evaluate``: value probe, cross-task alignment, task identifiability, smoothness,
   t-SNE) into ``RUN/diagnostics``;
6. writes the report (``vep report``) into ``RUN/report``.

Every step's output is its completion marker (``metadata.json``, ``summary.json``,
``metrics.json``): a finished step is skipped, an interrupted one resumes from its chunks
or checkpoints, so the runner can be stopped and restarted at any time.

The steps are jobs of a :class:`~vep_torchrl.jobs.JobGraph` (:func:`experiment_graph`),
each a module-level function of the config's dict and paths: ``executor: local`` runs
them one after another in this process, in the order above; ``executor: ray`` runs the
independent ones in parallel on Ray, on this machine or a cluster (``ray`` settings,
docs/running_at_scale.md).
"""

# re-exported (`X as X`) from the modules, whose __all__ name the public ones; the private ones are those tests import
from .config import BASELINE_ENCODERS as BASELINE_ENCODERS
from .config import STAGES as STAGES
from .config import ExperimentConfig as ExperimentConfig
from .config import _pretrain_config as _pretrain_config
from .config import _train_config as _train_config
from .config import check_steps as check_steps
from .graph import _check_unchanged as _check_unchanged
from .graph import experiment_graph as experiment_graph
from .graph import run_experiment as run_experiment

__all__ = ["BASELINE_ENCODERS", "STAGES", "ExperimentConfig", "check_steps", "experiment_graph", "run_experiment"]
