# The variants of experiments/xla_flags/gpu_xla_flags_check.sh and gpu_graphs_session.sh (sourced by both): per label
# its XLA_FLAGS, its --matmul-precision where not highest, and the default order.
G="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL --xla_gpu_graph_min_graph_size=1"
declare -A FLAGS=(
  [default]=""
  [graphs]="$G"
  [graphs_lock]="$G --xla_gpu_require_exclusive_lock=true"
  [graphs_unroll]="$G --xla_gpu_command_buffer_unroll_loops=true"
  [graphs_bf16x6]="$G"
  [triton_any]="--xla_gpu_triton_gemm_any=true"
  [graphs_triton]="$G --xla_gpu_triton_gemm_any=true"
)
declare -A PREC=([graphs_bf16x6]=BF16_BF16_F32_X6)  # the others: highest
ORDER=(default graphs graphs_lock graphs_unroll graphs_bf16x6 triton_any graphs_triton)
