"""Control laws of the firmware: pure functions and small stateful blocks (STYLE.md section 3).

* :mod:`.pd`: PD with gravity compensation (the seed's default law).
* :mod:`.pid`: PID with selectable anti-windup (back-calculation, conditional integration).
* :mod:`.feedforward`: Coulomb friction compensation and computed-torque feed-forward.
* :mod:`.saturation`: the torque limit of the law output.
* :mod:`.smith`: Smith predictor for a known loop delay, on the nominal robot model.

All torques are joint torques in N m, arrays of shape (n,).
"""
