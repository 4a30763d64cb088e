# The frozen encoder's patch tokens for one ImageBatch, in the same env order: what a policy that pools the
# tokens itself (attentive pooling, keypoints) reads instead of the encoder's pooled embedding.

std_msgs/Header header       # the ImageBatch's header
uint64 sequence              # the ImageBatch's sequence
string encoder               # which encoder made them (tokens of different encoders do not mix)
uint32 num_envs
uint32 num_tokens            # patch tokens L per image (the CLS token is not sent)
uint32 dim                   # token width D
uint16[] data                # (num_envs, num_tokens, dim) row-major, IEEE 754 half precision (binary16) bit patterns
