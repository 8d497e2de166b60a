// The weight function's depth factor of weighted blended OIT (MODEL.md 8.6), as
// jsmoke/_wboit.py's depth_weight: McGuire & Bavoil's eq. 8, z the view depth,
// g(z) = clamp(10 / (1e-5 + (|z|/10)^3 + (|z|/200)^6), 1e-2, 3e3); the weight is a g(z).
// Products, not pow, so that both back ends form the same float32 numbers.

float depth_weight(float z) {
    float u = abs(z) * 0.1;
    float v = abs(z) * 0.005;
    float v3 = v * v * v;
    return clamp(10.0 / (1e-5 + u * u * u + v3 * v3), 1e-2, 3e3);
}
