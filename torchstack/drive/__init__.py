"""Driving with her, by concept: :mod:`~torchstack.drive.planning` (the planner's announcements and the
receding-horizon drives of Alg. 4), :mod:`~torchstack.drive.online` (learning her while driving, SPEC 12),
:mod:`~torchstack.drive.envs` (the gymnasium environment, highway-env's) and :mod:`~torchstack.drive.pilot`
(a person at the keys, SPEC 16). Import from the subpackages."""
