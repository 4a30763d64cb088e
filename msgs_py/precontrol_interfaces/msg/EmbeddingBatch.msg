# The frozen encoder's embeddings of one ImageBatch, in the same env order.

std_msgs/Header header       # the ImageBatch's header
uint64 sequence              # the ImageBatch's sequence
string encoder               # which encoder made them (embeddings of different encoders do not mix)
uint32 num_envs
uint32 dim
float32[] data               # (num_envs, dim) row-major
