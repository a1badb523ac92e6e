# Recipe: cross-dataset evaluation of the route-token NGSIM planner (configs/ngsim_route.yaml) on MetaDrive's
# procedural scenes exported as a ScenarioNet database (benchmarks/metadrive_scenes.py); docs/data.md.
#   python -m stages.prepare configs/transfer_metadrive.yaml data.root=/tmp/metadrive_db
#   python -m stages.evaluate configs/ngsim_route.yaml configs/transfer_metadrive.yaml
#   python benchmarks/report_transfer.py outputs/ngsim_route/evaluate outputs/transfer/ngsim_route_on_metadrive
# Every scenario is test data (data.split=test): nothing here trains on it.
data:
  source: scenarionet
  root: ''
  out: data/metadrive
  split: test
eval:
  checkpoint: outputs/ngsim_route/sft/last.ckpt
  out: outputs/transfer/ngsim_route_on_metadrive
