python: "3.11"
build_dependencies:
  - pip
dependencies:
  - torch==2.13.0
  - -e ..
