# TensorBoard event files under <run dir>/tensorboard
name: tensorboard
