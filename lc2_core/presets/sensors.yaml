# LiDAR presets: data, not code. Elevations in degrees, top beam first.
# `uniform` sensors give fov_up / fov_down and a beam count; others give the full table.
os1-64:
  description: Ouster OS1-64 (the ViViD++ sensor), 64 x 1024, +-22.5 deg
  beams: 64
  fov_up_deg: 22.5
  fov_down_deg: -22.5
  columns: 1024
  max_range_m: 120.0
os1-128:
  description: Ouster OS1-128, 128 x 1024, +-22.5 deg
  beams: 128
  fov_up_deg: 22.5
  fov_down_deg: -22.5
  columns: 1024
  max_range_m: 120.0
hdl-64e:
  description: Velodyne HDL-64E (KITTI), 64 beams, +2 / -24.8 deg
  beams: 64
  fov_up_deg: 2.0
  fov_down_deg: -24.8
  columns: 2048
  max_range_m: 120.0
vlp-16:
  description: Velodyne VLP-16, 16 beams, +-15 deg
  beams: 16
  fov_up_deg: 15.0
  fov_down_deg: -15.0
  columns: 1800
  max_range_m: 100.0
