scanfit_project: 1
name: sample-small
units: m
markers:
  extra: []
subjects:
- id: s00
  height_m: 1.804
  weight_kg: 62.6
  standard_scan: s00_standing
  scans:
  - id: s00_standing
    mesh: s00/s00_standing.ply
    markers: s00/s00_standing.markers.csv
  - id: s00_seated
    mesh: s00/s00_seated.ply
    markers: s00/s00_seated.markers.csv
  - id: s00_pose02-bent-elbows
    mesh: s00/s00_pose02-bent-elbows.ply
    markers: s00/s00_pose02-bent-elbows.markers.csv
  - id: s00_pose03-raised-arms
    mesh: s00/s00_pose03-raised-arms.ply
    markers: s00/s00_pose03-raised-arms.markers.csv
  - id: s00_pose04-any
    mesh: s00/s00_pose04-any.ply
    markers: s00/s00_pose04-any.markers.csv
  - id: s00_pose05-bent-elbows
    mesh: s00/s00_pose05-bent-elbows.ply
    markers: s00/s00_pose05-bent-elbows.markers.csv
  - id: s00_pose06-any
    mesh: s00/s00_pose06-any.ply
    markers: s00/s00_pose06-any.markers.csv
  - id: s00_pose07-any
    mesh: s00/s00_pose07-any.ply
    markers: s00/s00_pose07-any.markers.csv
  - id: s00_pose08-any
    mesh: s00/s00_pose08-any.ply
    markers: s00/s00_pose08-any.markers.csv
  - id: s00_pose09-any
    mesh: s00/s00_pose09-any.ply
    markers: s00/s00_pose09-any.markers.csv
- id: s01
  height_m: 1.531
  weight_kg: 39.2
  standard_scan: s01_standing
  scans:
  - id: s01_standing
    mesh: s01/s01_standing.ply
    markers: s01/s01_standing.markers.csv
  - id: s01_seated
    mesh: s01/s01_seated.ply
    markers: s01/s01_seated.markers.csv
  - id: s01_pose02-bent-elbows
    mesh: s01/s01_pose02-bent-elbows.ply
    markers: s01/s01_pose02-bent-elbows.markers.csv
  - id: s01_pose03-raised-arms
    mesh: s01/s01_pose03-raised-arms.ply
    markers: s01/s01_pose03-raised-arms.markers.csv
  - id: s01_pose04-any
    mesh: s01/s01_pose04-any.ply
    markers: s01/s01_pose04-any.markers.csv
  - id: s01_pose05-bent-elbows
    mesh: s01/s01_pose05-bent-elbows.ply
    markers: s01/s01_pose05-bent-elbows.markers.csv
  - id: s01_pose06-any
    mesh: s01/s01_pose06-any.ply
    markers: s01/s01_pose06-any.markers.csv
  - id: s01_pose07-any
    mesh: s01/s01_pose07-any.ply
    markers: s01/s01_pose07-any.markers.csv
  - id: s01_pose08-any
    mesh: s01/s01_pose08-any.ply
    markers: s01/s01_pose08-any.markers.csv
  - id: s01_pose09-any
    mesh: s01/s01_pose09-any.ply
    markers: s01/s01_pose09-any.markers.csv
- id: s02
  height_m: 1.709
  weight_kg: 61.9
  standard_scan: s02_standing
  scans:
  - id: s02_standing
    mesh: s02/s02_standing.ply
    markers: s02/s02_standing.markers.csv
  - id: s02_seated
    mesh: s02/s02_seated.ply
    markers: s02/s02_seated.markers.csv
- id: s03
  height_m: 1.784
  weight_kg: 58.1
  standard_scan: s03_standing
  scans:
  - id: s03_standing
    mesh: s03/s03_standing.ply
    markers: s03/s03_standing.markers.csv
  - id: s03_seated
    mesh: s03/s03_seated.ply
    markers: s03/s03_seated.markers.csv
- id: s04
  height_m: 2.165
  weight_kg: 96.0
  standard_scan: s04_standing
  scans:
  - id: s04_standing
    mesh: s04/s04_standing.ply
    markers: s04/s04_standing.markers.csv
  - id: s04_seated
    mesh: s04/s04_seated.ply
    markers: s04/s04_seated.markers.csv
- id: s05
  height_m: 2.011
  weight_kg: 86.8
  standard_scan: s05_standing
  scans:
  - id: s05_standing
    mesh: s05/s05_standing.ply
    markers: s05/s05_standing.markers.csv
  - id: s05_seated
    mesh: s05/s05_seated.ply
    markers: s05/s05_seated.markers.csv
- id: s06
  height_m: 1.833
  weight_kg: 82.0
  standard_scan: s06_standing
  scans:
  - id: s06_standing
    mesh: s06/s06_standing.ply
    markers: s06/s06_standing.markers.csv
  - id: s06_seated
    mesh: s06/s06_seated.ply
    markers: s06/s06_seated.markers.csv
- id: s07
  height_m: 1.763
  weight_kg: 64.6
  standard_scan: s07_standing
  scans:
  - id: s07_standing
    mesh: s07/s07_standing.ply
    markers: s07/s07_standing.markers.csv
  - id: s07_seated
    mesh: s07/s07_seated.ply
    markers: s07/s07_seated.markers.csv
- id: s08
  height_m: 1.836
  weight_kg: 64.9
  standard_scan: s08_standing
  scans:
  - id: s08_standing
    mesh: s08/s08_standing.ply
    markers: s08/s08_standing.markers.csv
  - id: s08_seated
    mesh: s08/s08_seated.ply
    markers: s08/s08_seated.markers.csv
- id: s09
  height_m: 1.757
  weight_kg: 65.6
  standard_scan: s09_standing
  scans:
  - id: s09_standing
    mesh: s09/s09_standing.ply
    markers: s09/s09_standing.markers.csv
  - id: s09_seated
    mesh: s09/s09_seated.ply
    markers: s09/s09_seated.markers.csv
