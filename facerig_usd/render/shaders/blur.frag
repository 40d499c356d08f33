#version 450 core
// Texture-space diffusion, passes 2 and 3: one separable Gaussian per channel (sigma in texels), applied once
// vertically and once horizontally, that stands for the profile's wider Gaussians. Each texel's light counts by
// its coverage (alpha) and is divided by the covered weight, so the empty texels around the UV charts neither
// darken the charts' edges nor bleed into them; alpha comes out as the blurred coverage.
uniform sampler2D source;
uniform vec2 direction;                   // (1, 0) or (0, 1)
uniform vec3 sigma;
in vec2 texcoord;
out vec4 blurred;
void main() {
    vec2 texel = direction / vec2(textureSize(source, 0));
    float widest = max(sigma.r, max(sigma.g, sigma.b));
    int radius = int(ceil(3.0 * widest));
    vec3 light = vec3(0.0);
    vec3 covered = vec3(0.0);
    vec3 total = vec3(0.0);
    for (int k = -radius; k <= radius; ++k) {
        vec4 s = texture(source, texcoord + float(k) * texel);
        vec3 w = exp(-0.5 * float(k * k) / max(sigma * sigma, vec3(1e-6)));
        light += w * s.a * s.rgb;
        covered += w * s.a;
        total += w;
    }
    blurred = vec4(light / max(covered, vec3(1e-9)), covered.g / total.g);
}
