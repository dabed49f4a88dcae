"""The tip-force extractor (TFE): a neural network from the robot-side sensor to the tool tip.

The force sensor sits outside the patient, between the arm and the instrument, so besides the
tool–tissue force it reads the trocar's friction at the remote centre of motion (thesis §3.3.4,
eq. 38: f_robot + f_RCM + f_tip = 0). The TFE learns the tip force from the sensor reading and
the end-effector orientation: 7 inputs [F_robot (3, N), q (w, x, y, z)], eleven hidden layers
of 64 ReLU units, 3 linear outputs [F_tip (N)], trained with MSE and Adam on normalised data
split 68/17/15 into training, validation and test sets.

Beside the thesis' network, the temporal TFE: the same kind of network on the sample, its last
40 ms and hysteresis states of the motion (``features``), because a trocar seal's friction
depends on how the shaft has moved (``follower.trocar``).

Modules:

- ``network``   — training with torch (``train``, ``TFEConfig``, ``plot_loss_curve``); torch is
  needed only here, installed with the ``train`` extra.
- ``inference`` — the export format (``save_model``) and ``NumpyTFE``, the forward pass in numpy
  that the follower runs in its 2 kHz loop, without torch; ``ensemble_params``, several networks
  averaged in one.
- ``features``  — the temporal TFE's inputs, the same code offline and in the follower.
- ``extractor`` — trained extractors (either network, the physics baseline) as follower extractors.
- ``dataset``   — the thesis' experiments on the simulated world, and real recordings (CSV).
- ``baseline``  — the physics baseline (offset, weight, trocar friction by least squares).

This package imports none of them eagerly, so ``import follower.tfe.inference`` never pulls in
torch.
"""
