root_dir: ${hydra:runtime.cwd}
data_dir: ${oc.env:MOTION_RVQ_DATA_DIR,${oc.env:XDG_CACHE_HOME,${oc.env:HOME}/.cache}/motion-rvq}
output_dir: ${hydra:runtime.output_dir}
