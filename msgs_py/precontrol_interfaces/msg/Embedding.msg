# The frozen encoder's embedding of one camera image.

std_msgs/Header header       # the source image's header
uint64 sequence              # the sim step the image belongs to
uint32 env_id                # the env of the sim node that rendered the image
string encoder               # which encoder made it (embeddings of different encoders do not mix)
float32[] data               # (dim,)
