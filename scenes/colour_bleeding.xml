<?xml version="1.0" encoding="utf-8"?>
<!-- Colour-bleeding test: a "photo studio" in a closed 3 x 2.4 x 3 m room with mid-grey walls
     and a white luminous ceiling (a soft box). White objects (a sphere, a capped cylinder and
     a box) stand on a saturated green floor between two large, saturated, free-standing
     bounce boards, red on the left and blue on the right. The light is white, so every tint
     on the white objects is interreflected light: red on the faces turned to the red board,
     blue on those turned to the blue one, green on their lower halves. Each colour channel
     sees very different albedos, so the channels converge at different rates. The boards are
     two-sided (the front faces the objects, the back the side walls).
     Exercises: per-channel transport, twosided BSDFs, tessellated sphere/cylinder/disk, an
     emitter that is also a large reflector. Integrator depth is unbounded (-1) so the
     path-traced reference is unbiased. -->
<scene version="3.0.0">
    <integrator type="path">
        <integer name="max_depth" value="-1"/>
    </integrator>

    <sensor type="perspective" id="camera">
        <float name="fov" value="60"/>
        <string name="fov_axis" value="smaller"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0, 1.45, 1.45" target="0, 0.45, -0.55" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="64"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="256"/>
            <integer name="height" value="256"/>
            <string name="pixel_format" value="rgb"/>
            <string name="component_format" value="float32"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.8, 0.8, 0.8"/>
    </bsdf>
    <bsdf type="diffuse" id="wall">
        <rgb name="reflectance" value="0.55, 0.55, 0.55"/>
    </bsdf>
    <bsdf type="diffuse" id="green">
        <rgb name="reflectance" value="0.1, 0.5, 0.12"/>
    </bsdf>
    <bsdf type="twosided" id="red">
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.85, 0.05, 0.04"/>
        </bsdf>
    </bsdf>
    <bsdf type="twosided" id="blue">
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.05, 0.12, 0.85"/>
        </bsdf>
    </bsdf>

    <!-- Room: x in [-1.5, 1.5], y in [0, 2.4], z in [-1.5, 1.5]; every face points inwards. -->
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale x="1.5" y="1.5"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <ref id="green"/>
    </shape>
    <!-- The light: the whole ceiling is a white luminous panel (a studio soft box). -->
    <shape type="rectangle" id="ceiling-light">
        <transform name="to_world">
            <scale x="1.5" y="1.5"/>
            <rotate x="1" angle="90"/>
            <translate y="2.4"/>
        </transform>
        <ref id="wall"/>
        <emitter type="area">
            <rgb name="radiance" value="1.2, 1.2, 1.2"/>
        </emitter>
    </shape>
    <shape type="rectangle" id="back-wall">
        <transform name="to_world">
            <scale x="1.5" y="1.2"/>
            <translate y="1.2" z="-1.5"/>
        </transform>
        <ref id="wall"/>
    </shape>
    <shape type="rectangle" id="front-wall">
        <transform name="to_world">
            <scale x="1.5" y="1.2"/>
            <rotate y="1" angle="180"/>
            <translate y="1.2" z="1.5"/>
        </transform>
        <ref id="wall"/>
    </shape>
    <shape type="rectangle" id="left-wall">
        <transform name="to_world">
            <scale x="1.5" y="1.2"/>
            <rotate y="1" angle="90"/>
            <translate x="-1.5" y="1.2"/>
        </transform>
        <ref id="wall"/>
    </shape>
    <shape type="rectangle" id="right-wall">
        <transform name="to_world">
            <scale x="1.5" y="1.2"/>
            <rotate y="1" angle="-90"/>
            <translate x="1.5" y="1.2"/>
        </transform>
        <ref id="wall"/>
    </shape>

    <!-- Bounce boards, 1.2 x 1.8 m, standing on the floor, leaning back 15 degrees and turned
         60 degrees towards the middle of the room (front normals (+-0.84, 0.26, 0.48)). -->
    <shape type="rectangle" id="red-board">
        <transform name="to_world">
            <scale x="0.6" y="0.9"/>
            <rotate x="1" angle="-15"/>
            <rotate y="1" angle="60"/>
            <translate x="-0.9" y="0.87" z="-0.45"/>
        </transform>
        <ref id="red"/>
    </shape>
    <shape type="rectangle" id="blue-board">
        <transform name="to_world">
            <scale x="0.6" y="0.9"/>
            <rotate x="1" angle="-15"/>
            <rotate y="1" angle="-60"/>
            <translate x="0.9" y="0.87" z="-0.45"/>
        </transform>
        <ref id="blue"/>
    </shape>

    <!-- White objects between the boards. -->
    <shape type="sphere" id="sphere">
        <point name="center" x="-0.42" y="0.3" z="-0.3"/>
        <float name="radius" value="0.3"/>
        <ref id="white"/>
    </shape>
    <shape type="cylinder" id="cylinder">
        <transform name="to_world">
            <scale x="0.22" y="0.22" z="0.55"/>
            <rotate x="1" angle="-90"/>
            <translate x="0.38" z="-0.3"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="disk" id="cylinder-cap">
        <transform name="to_world">
            <scale value="0.22"/>
            <rotate x="1" angle="-90"/>
            <translate x="0.38" y="0.55" z="-0.3"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="cube" id="box">
        <transform name="to_world">
            <scale x="0.2" y="0.4" z="0.2"/>
            <rotate y="1" angle="45"/>
            <translate x="0" y="0.4" z="-0.95"/>
        </transform>
        <ref id="white"/>
    </shape>
</scene>
