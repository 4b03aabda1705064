# swarmd's gamma sample, one per consensus tick (swarmd_msgs/msg/SwarmdGamma, ROS 2).
# Published by swarmd's ros2:// transport over rmw_zenoh; see README.md, "ROS 2".
uint8 MODE_IDLE=0
uint8 MODE_TRAJECTORY=1
uint8 MODE_CONSENSUS=2

builtin_interfaces/Time stamp  # the sender's clock time at which gamma is valid
string owner                   # the sender's drone id
string mission                 # the mission id
uint64 epoch                   # the sender's boot time (ns): a restart makes it larger
uint64 seq                     # per-epoch message counter
float64 gamma                  # virtual time (s)
float64 gamma_dot              # its rate (s/s)
uint8 mode                     # one of MODE_*
uint8[] frame                  # the swarmd wire frame these fields came from (it may carry an
                               # HMAC tag); swarmd reads this, ROS 2 tools read the fields above;
                               # a node that is not swarmd leaves it empty
