"""The motion side of the pretrained text-to-motion evaluator (Guo et al. 2022, `text_mot_match`),
which embeds motions for FID and Diversity as the literature reports them.

Users download the evaluator themselves (MoMask's or T2M-GPT's scripts); the project never ships or
fetches its weights. Its checkpoints/ folder holds, per dataset (t2m = HumanML3D, kit = KIT-ML):

    <dir>/<dataset>/text_mot_match/model/finest.tar   the weights (a dict of state_dicts)
    <dir>/<dataset>/Comp_v6_KLD005/meta/{mean,std}.npy  the normalisation the evaluator expects

`load_evaluator` (files.py) reads the weights with `weights_only=True` (a file that needs pickle is
refused unless `evaluator.trust_checkpoint=true`), loads each module strictly and detects the
dataset from the movement encoder's input width. `T2MEvaluator.embed` (modules.py) maps
evaluator-normalised motions to 512-d embeddings: the foot contacts dropped, a conv encoder
downsampling time by 4, a bidirectional GRU over each motion's own tokens, its two final states
through a small MLP.

Speed: the GRU (hidden 1024, both directions) is nearly all of the cost. `embed` folds the
`input_emb` Linear into the GRU's input weights (W_ih W_emb, W_ih b_emb + b_ih, formed in float64),
so torch's GRU kernel projects 512-d instead of 1024-d inputs: about a quarter fewer FLOPs, the
same result to ~1e-6. `benchmarks/bench_evaluator.py` measures it 1.2-1.5x faster than the plain
module on a CPU, and faster than an explicit loop over the steps. `embed` also sorts the whole
input by length, so that each chunk's motions end together, and crops each chunk's frames to its
longest length + 4, past which the encoders see nothing.

fake.py: `save_random_evaluator` and `write_random_evaluator_dir` write an evaluator of the same
architecture and file format with random weights, for tests and benchmarks.
"""

from motion_rvq.evaluator.fake import (
    evaluator_meta_std,
    random_meta_stats,
    random_modules,
    save_random_evaluator,
    write_random_evaluator_dir,
)
from motion_rvq.evaluator.files import (
    EvaluatorFiles,
    evaluator_files,
    expected_shapes,
    load_evaluator,
    meta_std_warning,
    std_ratios,
)
from motion_rvq.evaluator.modules import (
    CHECKPOINT_FILE,
    CONTACT_DIMS,
    DATASETS,
    DEFAULT_CHUNK_SIZE,
    EMBED_DIM,
    META_DIR,
    META_STD_FACTOR,
    UNIT_LENGTH,
    EvaluatorError,
    MotionEncoderBiGRUCo,
    MovementConvEncoder,
    T2MEvaluator,
    TextEncoderBiGRUCo,
    fold_input_embedding,
)

__all__ = [
    "CHECKPOINT_FILE", "CONTACT_DIMS", "DATASETS", "DEFAULT_CHUNK_SIZE", "EMBED_DIM", "META_DIR",
    "META_STD_FACTOR", "UNIT_LENGTH", "EvaluatorError", "EvaluatorFiles", "MotionEncoderBiGRUCo",
    "MovementConvEncoder", "T2MEvaluator", "TextEncoderBiGRUCo", "evaluator_files", "evaluator_meta_std",
    "expected_shapes", "fold_input_embedding", "load_evaluator", "meta_std_warning", "random_meta_stats",
    "random_modules", "save_random_evaluator", "std_ratios", "write_random_evaluator_dir",
]  # fmt: skip
