"""Where each block sits in Supercombo's 6472-float output (openpilot 0.8.x driving.cc)."""
from common.constants import TRAJECTORY_SIZE

DESIRE_LEN = 8
DESIRE_PRED_SIZE = 32
OTHER_META_SIZE = 48
NUM_META_INTERVALS = 5
META_STRIDE = 7

PLAN_MHP_N = 5
PLAN_MHP_COLUMNS = 15  # position xyz, velocity xyz, acceleration xyz, rotation xyz, rotation rate xyz
PLAN_MHP_VALS = PLAN_MHP_COLUMNS * TRAJECTORY_SIZE
PLAN_MHP_GROUP_SIZE = 2 * PLAN_MHP_VALS + 1  # means, stds, probability

LEAD_MHP_N = 2
LEAD_TRAJ_LEN = 6
LEAD_PRED_DIM = 4  # x, y, v, a
LEAD_MHP_VALS = LEAD_PRED_DIM * LEAD_TRAJ_LEN
LEAD_MHP_SELECTION = 3
LEAD_MHP_GROUP_SIZE = 2 * LEAD_MHP_VALS + LEAD_MHP_SELECTION
LEAD_T = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0)
LEAD_T_OFFSETS = (0.0, 2.0, 4.0)

POSE_SIZE = 12
STATE_SIZE = 512

PLAN_IDX = 0
LL_IDX = PLAN_IDX + PLAN_MHP_N * PLAN_MHP_GROUP_SIZE         # 4955
LL_PROB_IDX = LL_IDX + 4 * 2 * 2 * TRAJECTORY_SIZE            # 5483
RE_IDX = LL_PROB_IDX + 8                                      # 5491
LEAD_IDX = RE_IDX + 2 * 2 * 2 * TRAJECTORY_SIZE               # 5755
LEAD_PROB_IDX = LEAD_IDX + LEAD_MHP_N * LEAD_MHP_GROUP_SIZE   # 5857
DESIRE_STATE_IDX = LEAD_PROB_IDX + 3                          # 5860
META_IDX = DESIRE_STATE_IDX + DESIRE_LEN                      # 5868
POSE_IDX = META_IDX + OTHER_META_SIZE + DESIRE_PRED_SIZE      # 5948
STATE_IDX = POSE_IDX + POSE_SIZE                              # 5960
OUTPUT_SIZE = STATE_IDX + STATE_SIZE                          # 6472
assert OUTPUT_SIZE == 6472
