# Active/passive UWB role allocation of one tick of the 5 Hz loop (uwbledger).
# node_ids[i] has role roles[i]; the arrays have the same length.
uint8 ROLE_PASSIVE=0
uint8 ROLE_ACTIVE=1

std_msgs/Header header   # stamp: tick time; frame_id: frame of the positions used
uint32 tick              # tick index since the start of the run
uint16[] node_ids        # 1-based UWB node ids, as on the ledger
uint8[] roles            # ROLE_ACTIVE (two-way ranging) or ROLE_PASSIVE (TDoA listener)
float64 cost             # value of the allocation's cost function (cost's own units)
string source            # positions the allocation was computed from: "uwb" or "mocap"
string ledger_tx         # ledger transaction id that recorded it ("" if not recorded)
