# Recipe: NAVSIM / OpenScene logs (navsim_logs/<split>/*.pkl, sensor_blobs/, maps/) as the data source; give the
# dataset's folder on the command line:
#   python -m stages.prepare configs/navsim.yaml data.root=/path/to/dataset
data:
  source: navsim
  navsim_split: mini
  out: data/navsim
