"""agents: scan-planning policies, survey runs, reinforcement learning and comparisons.

Policies act on ``InspectStation-v1``'s observation plus the station's geometry (the viewpoint
library and its visibility), never on ground truth. ``python -m agents survey`` runs one
policy on one station and writes a report; ``train`` fits a stable-baselines3 policy;
``evaluate`` compares policies on held-out random stations.
"""
