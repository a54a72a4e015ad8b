# loss = BCE_balanced + geom_loss_weight * [step >= geom_loss_start] * L_geom
#        + distill_weight * L_distill (BCE against a teacher weight's probabilities; off without distill_from)
#        + prune_loss_weight * mean_k BCE_balanced(pruning head k) (models with model.prune_heads)
geom_loss_weight: 0.5
geom_loss_start: 20000
geom_clamp: 0.1
distill_from: null     # a teacher weight (name or path), e.g. pose-v3 for a smaller network
distill_weight: 1.0
prune_loss_weight: 1.0
