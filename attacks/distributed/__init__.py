"""Data parallelism with torch.distributed: universal PGD, dataset generation and the joint
localizer training split across processes (gloo on CPU, NCCL on GPUs, one process a GPU).

Every job runs the same code on each rank with a `DistContext` (rank, world size, device):

- **PGD** (`distributed_universal_pgd`): the attack term is a mean over the split, so its
  gradient w.r.t. the speaker amplitudes (and position) is a sum of per-sample terms. Each
  rank holds a contiguous shard of the split aligned to `cfg.batch_size` batches, sums its
  batches' gradients, and one all-reduce per iteration (gradients + the loss sum in one
  float64 buffer) gives every rank the full gradient; the penalty and the Adam / sign step
  are then computed identically everywhere, so every rank holds the same perturbation and
  takes the same early-stopping decision (on the all-reduced objective).
- **Dataset** (`generate_dataset`): each rank synthesizes a contiguous slice of the pose
  list and writes its own shard file; `load_dataset` reassembles them in pose order.
- **Training** (`distributed_train`): every rank takes a slice of each global batch; the
  localizer's input standardization (BatchNorm1d without affine parameters) uses the
  *global* batch statistics (`GlobalBatchNorm1d`, two all-reduces forward, two backward);
  the gradients of the localizer *and* of the modulation amplitudes are summed in one
  flat all-reduce per step. Same seed and global batch -> the weights of one process
  (`attacks.train.train`), to float rounding.

One module a job: `core` (process groups, collectives, sharding), `pgd`, `dataset`,
`training` (`DataParallelStep` for `attacks.train.train_loop`), `launcher`; this package
re-exports their public names, and `python -m attacks.distributed` runs the command line
(`__main__`: attacks.cli_distributed).

Launch: `torchrun --nproc_per_node N -m attacks.distributed pgd|dataset|train ...` (one
process a GPU with NCCL, device cuda:LOCAL_RANK), or `python -m attacks.distributed CMD
--nproc N ...`, which spawns N gloo workers on this machine (`launch`). Process groups
get a timeout (`--timeout`, datetime.timedelta): a rank that dies or hangs makes the
others' collectives fail within it, and the launcher stops the job with an error naming
the rank.
"""

from attacks.distributed.core import (  # noqa: F401  (re-exported: the public API of the jobs)
    DEFAULT_TIMEOUT_S,
    NVLS_ENV,
    DistContext,
    _comm_device,
    all_reduce_flat,
    all_reduce_sum,
    check_same_on_all_ranks,
    init_distributed,
    shard_range,
    shutdown,
    single_process,
)
from attacks.distributed.dataset import SHARD_NAME, generate_dataset, load_dataset  # noqa: F401
from attacks.distributed.launcher import free_port, launch  # noqa: F401
from attacks.distributed.pgd import (  # noqa: F401
    NOISE_BATCH_STRIDE,
    distributed_budget_scale,
    distributed_universal_pgd,
    shard_attack_gradient,
)
from attacks.distributed.training import (  # noqa: F401
    DataParallelStep,
    GlobalBatchNorm1d,
    distributed_train,
    use_global_batch_norm,
    use_plain_batch_norm,
)
