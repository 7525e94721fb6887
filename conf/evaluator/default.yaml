# The text-to-motion evaluator of Guo et al. 2022, for FID and Diversity (EvaluatorConfig in
# motion_rvq/config/schema.py). Never shipped or fetched: download it with MoMask's
# prepare/download_evaluator.sh or T2M-GPT's dataset/prepare/download_extractor.sh, then
#   evaluator.dir=<its checkpoints/ folder>   (holding t2m/ and kit/)
# or the three files: evaluator.checkpoint=.../text_mot_match/model/finest.tar
#   evaluator.mean_path=.../Comp_v6_KLD005/meta/mean.npy evaluator.std_path=.../meta/std.npy
#   dataset: auto (t2m for 263 features, kit for 251) | t2m | kit
#   trust_checkpoint: true allows a checkpoint that needs pickle (arbitrary code) to load
#   every_n_val: motion-rvq-train logs val/fid every this many validations
defaults:
  - /schema/evaluator@_here_
