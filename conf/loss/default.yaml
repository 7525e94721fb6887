# loss = rec + global_weight * global (root dims) + vel_weight * vel + commit_weight * commit
global_weight: 1.5
vel_weight: 2.0
commit_weight: 0.02
