# DL3013 asks to pin pip packages: the only unpinned install is this repository itself (".[service]").
ignored:
  - DL3013
