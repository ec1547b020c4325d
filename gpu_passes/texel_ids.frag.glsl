#version 330
// Texel maps, pass 2 (MAX blending): the largest surface id covering each supersample.
// Ids are exact in float32 below 2^24.
flat in float v_id;

out float out_id;

void main() {
    out_id = v_id;
}
