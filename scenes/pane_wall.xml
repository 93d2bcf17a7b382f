<?xml version="1.0" encoding="utf-8"?>
<!-- Inverse lighting validation (issue 15), a scene the map fits were not developed on: a
     closed 5 x 3 x 4 m room whose left wall is one area emitter, a grid of 3 x 2 panes
     (1.33 x 1.5 m) of which 4 glow in different colours (textures/wall_panes.exr: radiance 0
     to 6 W/m^2/sr, nearest filtering; columns along the wall's u, from z = +2 to z = -2,
     row 0 at the bottom). Neither camera sees the left wall: both look away from it, so the
     panes' strengths and colours reach the images only as light on the other walls, the
     floor, the ceiling, a box and a sphere. The left wall also reflects (0.6). Integrator
     depth -1: the path-traced targets are unbiased. -->
<scene version="3.0.0">
    <integrator type="path">
        <integer name="max_depth" value="-1"/>
    </integrator>

    <sensor type="perspective" id="towards-back">
        <float name="fov" value="40"/>
        <string name="fov_axis" value="y"/>
        <transform name="to_world">
            <lookat origin="-2.2, 1.6, 1.7" target="2.5, 1.0, -1.5" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="16"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="160"/>
            <integer name="height" value="120"/>
            <string name="pixel_format" value="rgb"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <sensor type="perspective" id="towards-front">
        <float name="fov" value="40"/>
        <string name="fov_axis" value="y"/>
        <transform name="to_world">
            <lookat origin="-2.2, 1.4, -1.7" target="2.5, 1.1, 1.6" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="16"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="160"/>
            <integer name="height" value="120"/>
            <string name="pixel_format" value="rgb"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.75, 0.75, 0.75"/>
    </bsdf>

    <shape type="rectangle" id="panes">
        <transform name="to_world">
            <scale x="2" y="1.5"/>
            <rotate y="1" angle="90"/>
            <translate x="-2.5" y="1.5"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.6, 0.6, 0.6"/>
        </bsdf>
        <emitter type="area">
            <texture type="bitmap" name="radiance">
                <string name="filename" value="textures/wall_panes.exr"/>
                <string name="filter_type" value="nearest"/>
            </texture>
        </emitter>
    </shape>
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale x="2.5" y="2"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.45, 0.4, 0.35"/>
        </bsdf>
    </shape>
    <shape type="rectangle" id="ceiling">
        <transform name="to_world">
            <scale x="2.5" y="2"/>
            <rotate x="1" angle="90"/>
            <translate y="3"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="back">
        <transform name="to_world">
            <scale x="2.5" y="1.5"/>
            <translate y="1.5" z="-2"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.3, 0.45, 0.6"/>
        </bsdf>
    </shape>
    <shape type="rectangle" id="front">
        <transform name="to_world">
            <scale x="2.5" y="1.5"/>
            <rotate y="1" angle="180"/>
            <translate y="1.5" z="2"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="right">
        <transform name="to_world">
            <scale x="2" y="1.5"/>
            <rotate y="1" angle="-90"/>
            <translate x="2.5" y="1.5"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="cube" id="box">
        <transform name="to_world">
            <scale x="0.4" y="0.5" z="0.4"/>
            <rotate y="1" angle="30"/>
            <translate x="0.6" y="0.5" z="-0.6"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.6, 0.3"/>
        </bsdf>
    </shape>
    <shape type="sphere" id="ball">
        <point name="center" x="-0.9" y="0.45" z="0.8"/>
        <float name="radius" value="0.45"/>
        <ref id="white"/>
    </shape>
</scene>
