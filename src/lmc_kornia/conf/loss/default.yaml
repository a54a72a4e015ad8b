# loss = BCE_balanced + geom_loss_weight * [step >= geom_loss_start] * L_geom
geom_loss_weight: 0.5
geom_loss_start: 20000
geom_clamp: 0.1
