# NAVSIM agent config for cddrive's planner (copy to navsim/planning/script/config/common/agent/cddrive_agent.yaml):
#   python navsim/planning/script/run_pdm_score_one_stage.py train_test_split=navtest agent=cddrive_agent \
#       agent.checkpoint_path=/path/to/last.pt experiment_name=cddrive
# cddrive must be importable in NAVSIM's environment (pip install -e <cddrive checkout>).
_target_: pipelines.evaluate.navsim_agent.CdDriveAgent
_convert_: all
agent: cddrive                 # cddrive | ego-status-mlp | constant-velocity
checkpoint_path: null          # a `cddrive train` last.pt (cddrive, ego-status-mlp)
candidate_set: unified         # unified | vocab | refined
num_candidates: null
device: auto
trajectory_sampling:
  _target_: nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling
  _convert_: all
  time_horizon: 4
  interval_length: 0.5
